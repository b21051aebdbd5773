"""SIGTERM and Ctrl-C end a command within 2 s, even inside a long numpy or numba call.

The signal raises in the main thread as usual (``SystemExit``, ``KeyboardInterrupt``), so the
normal clean-up runs when Python gets control back. A numba kernel or a large numpy operation
holds the main thread for as long as it runs, though; so a watchdog thread, woken by the signal
itself (``signal.set_wakeup_fd``), gives the main thread :data:`GRACE_S` and then removes every
temporary output still on disk and ends the process. Worker processes end with it
(``PR_SET_PDEATHSIG``, :mod:`gapperc.workers`).
"""
from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Iterator

from gapperc.files import remove_live_temporaries

GRACE_S = 1.0
"""How long the main thread has to clean up after a signal before the watchdog does it."""
ENDING = (signal.SIGTERM, signal.SIGINT)


def _terminate(signum, frame):
    raise SystemExit(128 + signum)


def _watch(fd: int, done: threading.Event) -> None:
    while True:
        try:
            b = os.read(fd, 1)
        except OSError:
            return
        if not b:  # the command ended: the write end is closed
            os.close(fd)
            return
        if b[0] in ENDING and not done.wait(GRACE_S):
            remove_live_temporaries()
            os.write(2, b"gapperc: interrupted\n")
            os._exit(128 + b[0])


@contextlib.contextmanager
def ending_promptly() -> Iterator[None]:
    """Within the block SIGTERM raises ``SystemExit(143)``, and SIGTERM or Ctrl-C end the process
    after at most :data:`GRACE_S` (temporaries removed) if the main thread cannot act on them. A
    no-op outside the main thread (signals belong to it)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    r, w = os.pipe()
    os.set_blocking(w, False)
    done = threading.Event()
    before = signal.signal(signal.SIGTERM, _terminate)
    old_fd = signal.set_wakeup_fd(w, warn_on_full_buffer=False)
    threading.Thread(target=_watch, args=(r, done), daemon=True, name="gapperc-signals").start()
    try:
        yield
    finally:
        done.set()
        signal.set_wakeup_fd(old_fd)
        signal.signal(signal.SIGTERM, before)
        os.close(w)
