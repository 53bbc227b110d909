"""``python -m crrl_mj.eval``: see :mod:`crrl_mj.eval.cli`."""

from crrl_mj.eval.cli import main

raise SystemExit(main())
