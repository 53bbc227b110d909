"""What every process that renders does first, and how a dead worker process is reported.

With the CUDA build of torch, importing triton (which ``tensordict`` pulls in through
``torch._dynamo``) after Mesa's llvmpipe has rendered in the same process crashes that process
(a segfault in the worker, seen by the main process only as "Connection reset by peer");
imported before the first render it is harmless. :func:`preload_compiler_stack` imports it
first; every world worker (``vectorization=async`` with or without ``worlds_per_process``, Ray
actors), DAgger worker and evaluation worker calls it before it builds a world. With the CPU
build there is no triton and the import costs only what ``tensordict`` costs anyway.

:func:`describe_exit` turns a worker's exit status into words for the one-line error a
caller shows when a worker died (``killed by signal SIGSEGV``, ``exit code 1``).
"""

from __future__ import annotations

import signal
import sys


def preload_compiler_stack() -> None:
    """Import triton (where installed), ``torch._dynamo`` and ``tensordict`` now, before this
    process renders (see the module docstring). A no-op for what is missing."""
    import importlib.util

    for name in ("torch", "triton", "torch._dynamo", "tensordict"):
        if name in sys.modules:
            continue
        try:
            if name == "triton" and importlib.util.find_spec("triton") is None:
                continue  # the CPU build of torch: no triton
            __import__(name)
        except Exception:  # noqa: BLE001 - a broken optional stack must not stop a world; torch's own import errors surface later
            continue


def describe_exit(exitcode: int | None) -> str:
    """``"killed by signal SIGSEGV (exit code -11)"``, ``"exit code 1"``, or ``"still running"``
    for a ``multiprocessing`` exit code."""
    if exitcode is None:
        return "still running"
    if exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        return f"killed by signal {name} (exit code {exitcode})"
    return f"exit code {exitcode}"


def dead_workers(processes) -> str:
    """``"worker 1 (pid 123) killed by signal SIGSEGV (exit code -11)"`` for every process in
    ``processes`` that has ended ("" when all run); waits up to 0.5 s for each to end."""
    found = []
    for i, proc in enumerate(processes or ()):
        try:
            proc.join(timeout=0.5)
        except (AssertionError, ValueError, OSError):  # not started here, or already closed
            pass
        code = getattr(proc, "exitcode", None)
        if code is not None:
            found.append(f"worker {i} (pid {proc.pid}) {describe_exit(code)}")
    return "; ".join(found)


__all__ = ["dead_workers", "describe_exit", "preload_compiler_stack"]
