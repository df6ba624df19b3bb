"""``python -m sb3_dpc.report``: see :mod:`sb3_dpc.experiments.report`."""

import sys

from sb3_dpc.experiments.report import main

if __name__ == "__main__":
    sys.exit(main())
