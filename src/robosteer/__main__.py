from robosteer.cli import main

if __name__ == "__main__":  # not when a spawned worker process imports this module as __mp_main__
    main()
