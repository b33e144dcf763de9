"""How a ``bullet-cbf`` command ends: Ctrl-C told from a controller's own
KeyboardInterrupt (:func:`user_interrupts`), the exit status after it
(:data:`INTERRUPTED`), and exiting without waiting for threads a controller left
running (:func:`exit_now`)."""

from __future__ import annotations

import os
import signal
import sys
import threading
from typing import Any

INTERRUPTED = 130
"""Exit status after Ctrl-C (128 + SIGINT): the command stopped, nothing half-written."""


def user_interrupts() -> Any:
    """Install :func:`bullet_cbf.control.on_sigint` for a command (so that a controller
    that raises KeyboardInterrupt is told from the user's Ctrl-C); returns the handler it
    replaced, or None when Python's default one was not installed (then left alone)."""
    if threading.current_thread() is not threading.main_thread():
        return None
    if signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        return None
    from bullet_cbf.containment import listen_for_ctrl_c

    return listen_for_ctrl_c()


def restore_interrupts(previous: Any) -> None:
    """Put back the SIGINT handler :func:`user_interrupts` replaced (if it did)."""
    if previous is not None:
        signal.signal(signal.SIGINT, previous)


def exit_now(status: int) -> None:
    """Exit with ``status``, without waiting for threads that are still running and not
    daemons (a controller's: the interpreter would wait for them forever after the
    command's outputs are written); says which ones were left."""
    left = [
        t
        for t in threading.enumerate()
        if t is not threading.main_thread() and t.is_alive() and not t.daemon
    ]
    if not left:
        sys.exit(status)
    names = ", ".join(t.name for t in left)
    print(
        f"bullet-cbf: warning: {len(left)} thread(s) still running ({names}), started by a "
        "controller; exiting without waiting for them",
        file=sys.stderr,
    )
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status)
