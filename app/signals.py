"""Keep Python's SIGTERM handling when native libraries install their own.

pycolmap initialises glog on import, and glog's failure handler takes SIGTERM: a process
told to stop then prints a ~35-line native stack trace ("*** Aborted at … SIGTERM received
by PID …") instead of stopping quietly, whatever handler Python (or gunicorn, or the worker)
had installed. Importing pycolmap once, first thing in the main thread, with SIGTERM blocked,
and then re-installing the handler Python believes is in place restores the intended
behaviour for good (glog only installs its handler on the first import); a SIGTERM that
arrives during the import waits, blocked, and then reaches Python's handler. Crash signals
(SIGSEGV, SIGABRT) keep glog's trace: that one is useful.
"""

from __future__ import annotations

import signal
import threading


def keep_python_sigterm() -> None:
    if threading.current_thread() is not threading.main_thread():
        return  # signal.signal works only there; the main thread's call already did it
    current = signal.getsignal(signal.SIGTERM)
    blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
    try:
        import pycolmap  # noqa: F401  (loaded now, so glog's handler is installed before ours)

        signal.signal(signal.SIGTERM, current if current is not None else signal.SIG_DFL)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
