"""A guard for the fuzzers: a hang fails the example instead of stopping the suite."""

from __future__ import annotations

import contextlib
import signal


@contextlib.contextmanager
def time_limit(seconds: float = 60.0):
    """Fail an example that takes `seconds`: a guard against a hang, far above any real example (no deadline)."""

    def hang(*_):
        raise TimeoutError(f"an example took over {seconds} s: the reader hangs")

    if not hasattr(signal, "setitimer"):  # not on Windows: hypothesis's deadline only
        yield
        return
    previous = signal.signal(signal.SIGALRM, hang)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
