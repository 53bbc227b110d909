"""Exceptions of the evaluation package."""

from __future__ import annotations


class EvalError(RuntimeError):
    """The evaluation could not finish (a worker failed, an MCAP file is missing or bad).

    The message is one line; the CLI prints it as ``error: ...`` and exits 1.
    """
