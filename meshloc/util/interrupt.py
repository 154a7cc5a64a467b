"""Stop long runs cleanly on SIGTERM as well as Ctrl-C.

Python turns SIGINT into :class:`KeyboardInterrupt`; a batch system or ``kill`` sends SIGTERM,
whose default action ends the process at once, losing the finally blocks that write what was
finished. :func:`terminate_as_interrupt` routes SIGTERM through the same exception for the
duration of a run (main thread only; elsewhere it does nothing).
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator


def _raise_interrupt(signum, frame) -> None:  # noqa: ARG001 - signal handler signature
    raise KeyboardInterrupt(f"signal {signum}")


@contextlib.contextmanager
def terminate_as_interrupt() -> Iterator[None]:
    """Within the block, SIGTERM raises KeyboardInterrupt in the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
