"""Graceful stop on SIGINT / SIGTERM: finish the iteration, save, close files, exit 130 / 143."""

from __future__ import annotations

import signal
from collections.abc import Callable
from contextlib import contextmanager

EXIT_CODES = {signal.SIGINT: 130, signal.SIGTERM: 143}


class StopSignal:
    """Records the first SIGINT/SIGTERM and calls ``on_stop``; a second SIGINT aborts at once."""

    def __init__(self, on_stop: Callable[[], None] | None = None) -> None:
        self.on_stop = on_stop
        self.signum: int | None = None

    @property
    def exit_code(self) -> int:
        """130 (SIGINT), 143 (SIGTERM) or 0 when no signal arrived."""
        return EXIT_CODES.get(self.signum, 0) if self.signum is not None else 0

    def _handle(self, signum, frame) -> None:
        if self.signum is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt  # second Ctrl-C: stop now
        self.signum = signum
        name = signal.Signals(signum).name
        print(f"\n{name} received: finishing the current iteration, saving and closing files "
              "(Ctrl-C again to abort at once)", flush=True)
        if self.on_stop is not None:
            self.on_stop()


@contextmanager
def graceful_stop(on_stop: Callable[[], None] | None = None):
    """Install the handlers for the duration of the block; yields the :class:`StopSignal`."""
    stop = StopSignal(on_stop)
    previous = {s: signal.getsignal(s) for s in EXIT_CODES}
    for s in EXIT_CODES:
        signal.signal(s, stop._handle)
    try:
        yield stop
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
