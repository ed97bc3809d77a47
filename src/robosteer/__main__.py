from robosteer.cli import main

main()
