"""``python -m crrl_mj.causal`` -> ``crrl_mj.causal.cli.main``."""

import sys

from crrl_mj.causal.cli import main

if __name__ == "__main__":
    sys.exit(main())
