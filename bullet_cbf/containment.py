"""Containing a controller: the wall-time budget of one call (:func:`time_budget`, a
SIGALRM interval timer that raises only inside the call) and which of the exceptions
that come out of a controller's code are its errors (:func:`contained`) rather than the
user's Ctrl-C.  :mod:`bullet_cbf.control` re-exports these names."""

from __future__ import annotations

import contextlib
import math
import signal
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any


# -- the time budget of one call --------------------------------------------------------------
class ControllerTimeout(BaseException):
    """A controller call overran its wall-time budget (raised inside the call).

    A BaseException, so that a controller's own ``except Exception`` cannot swallow it.
    """


_CALLS: list[tuple[float, Any]] = []
"""The call in progress: (its budget [s], the frame of the code that made it), or empty
when no call is armed."""

_BUDGET_CODE = {
    contextlib._GeneratorContextManager.__enter__.__code__,
    contextlib._GeneratorContextManager.__exit__.__code__,
}
"""Code of the budget's own entry and exit: an alarm that lands there does not raise."""


def _on_alarm(signum: int, frame: Any) -> None:
    """Raise :class:`ControllerTimeout` only inside the armed call: in the body of the
    caller's ``with time_budget(...)`` or in code it calls (the controller), never in the
    budget's own entry and exit (contextlib's ``__enter__``/``__exit__`` and the timer's
    bookkeeping under them), so that a late or repeated alarm cannot interrupt the
    disarming, at any budget."""
    if not _CALLS:
        return
    seconds, caller = _CALLS[-1]
    inner = None
    while frame is not None and frame is not caller:
        inner, frame = frame, frame.f_back
    if frame is caller and (inner is None or inner.f_code not in _BUDGET_CODE):
        raise ControllerTimeout(f"took longer than its {seconds:g} s budget")


def _timer_usable() -> bool:
    # signals reach the main thread only; Windows has no setitimer
    return hasattr(signal, "setitimer") and threading.current_thread() is threading.main_thread()


@contextlib.contextmanager
def alarm_handler(seconds: float | None) -> Iterator[None]:
    """The SIGALRM handler of :func:`time_budget`, installed for a block of calls with
    that budget (one control tick: one install instead of one per car, ~30 µs each) and
    the previous handler restored after it, the timer disarmed first; nothing when there
    is no budget."""
    if (
        seconds is None
        or not math.isfinite(seconds)
        or not _timer_usable()
        or signal.getsignal(signal.SIGALRM) is _on_alarm
    ):
        yield
        return
    ours = signal.getitimer(signal.ITIMER_REAL)[0] == 0.0  # no one else's timer runs
    previous = signal.signal(signal.SIGALRM, _on_alarm)
    try:
        yield
    finally:
        if ours:  # whatever ended the block, no alarm of ours may reach the old handler
            signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, previous)


@contextlib.contextmanager
def time_budget(seconds: float | None) -> Iterator[None]:
    """Interrupt the block with :class:`ControllerTimeout` after ``seconds`` of wall time.

    A SIGALRM interval timer (``setitimer``), armed for the block and always disarmed
    afterwards, the previous handler restored (see :func:`alarm_handler`).  Python checks
    for signals between bytecodes, so a pure-Python ``sleep`` or loop is interrupted on
    time; a call that blocks inside C code (a solver that never returns) is interrupted
    when it returns to Python.  The alarm raises only in code the block calls
    (:func:`_on_alarm`), so any budget is safe; the scenario's bounds are
    :data:`~bullet_cbf.scenario.MIN_CONTROLLER_TIMEOUT` to ``MAX_DURATION``.  Where a
    timer cannot be used — outside the main thread (signals go to the main thread only),
    on platforms without SIGALRM, or while another ITIMER_REAL runs (it is left alone) —
    the block runs without a budget.
    """
    if (
        seconds is None
        or not math.isfinite(seconds)
        or not _timer_usable()
        or signal.getitimer(signal.ITIMER_REAL)[0] > 0.0
    ):
        yield
        return
    caller = sys._getframe(2)  # the frame with the ``with`` (above contextlib's __enter__)
    with alarm_handler(seconds):
        start = time.perf_counter()
        _CALLS.append((seconds, caller))
        try:
            # repeating, in case the controller swallows one (``except BaseException``)
            signal.setitimer(signal.ITIMER_REAL, seconds, max(min(seconds, 0.1), 1e-3))
            yield
            if time.perf_counter() - start > seconds:  # the alarm came while in C code
                raise ControllerTimeout(f"took longer than its {seconds:g} s budget")
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0.0)
            _CALLS.clear()


# -- what a controller's exception is --------------------------------------------------------
_USER_INTERRUPT: list[bool] = []
"""Set by :func:`on_sigint`: the user pressed Ctrl-C."""


def on_sigint(signum: int, frame: Any) -> None:
    """The command line's SIGINT handler: Python's own (KeyboardInterrupt), remembering
    that the interrupt is the user's (:func:`contained`)."""
    _USER_INTERRUPT.append(True)
    raise KeyboardInterrupt


def listen_for_ctrl_c() -> Any:
    """Install :func:`on_sigint` (no Ctrl-C seen yet); returns the handler it replaced."""
    _USER_INTERRUPT.clear()
    return signal.signal(signal.SIGINT, on_sigint)


def contained(exc: BaseException) -> bool:
    """True when ``exc``, raised out of a controller's code, is that controller's error
    (its car brakes, the error is logged and the run goes on): any Exception, an overrun
    of its budget, ``SystemExit`` (``sys.exit()`` in a controller) and a
    ``KeyboardInterrupt`` that is not the user's Ctrl-C.  A KeyboardInterrupt is the
    user's when the command line's handler (:func:`on_sigint`) saw SIGINT, or under
    Python's default handler, where the two cannot be told apart; where SIGINT is
    ignored (a batch worker) it never is."""
    if isinstance(exc, KeyboardInterrupt):
        handler = signal.getsignal(signal.SIGINT)
        if handler is signal.SIG_IGN:
            return True
        return handler is on_sigint and not _USER_INTERRUPT
    return isinstance(exc, Exception | SystemExit | ControllerTimeout)
