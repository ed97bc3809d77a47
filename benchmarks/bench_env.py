"""MemTable and simulator stepping throughput: the program is ``robosteer.bench.env`` (also ``robosteer bench
env``), so it runs from an installed package; this file runs it from a checkout."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from robosteer.bench.env import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
