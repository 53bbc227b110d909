"""Entry point of ``python -m crrl_mj.telemetry`` (see :mod:`crrl_mj.telemetry.cli`)."""

import sys

from .cli import main

sys.exit(main())
