"""The speed/accuracy benchmark (same as `jsmoke bench`): sweeps, CSV, charts, targets.

    python benchmarks/bench.py --out docs/bench      # here (CPU) or on a GPU machine
    python benchmarks/bench.py --quick --out /tmp/b # a smoke test of the script itself
"""

import sys

from jsmoke.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))
