"""``python -m sb3_dpc.sweep``: see :mod:`sb3_dpc.experiments.sweep_cli`."""

import sys

from sb3_dpc.experiments.sweep_cli import main

if __name__ == "__main__":
    sys.exit(main())
