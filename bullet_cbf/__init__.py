"""bullet_cbf: full-size cars in pybullet, parametric CBF drivers, CMS causality, learned α."""

from __future__ import annotations

__version__ = "0.1.0"


def _import_pybullet_quietly() -> None:
    """Import pybullet with its "pybullet build time: ..." banner (printed by the C module
    on import, to stderr) sent to /dev/null; every later ``import pybullet`` is silent."""
    import os
    import sys

    if "pybullet" in sys.modules:
        return
    for stream in (sys.stdout, sys.stderr):
        if stream is not None:
            stream.flush()
    try:
        saved = [os.dup(1), os.dup(2)]
    except OSError:  # no usable stdout/stderr descriptors: nothing to hide
        import pybullet

        return
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        os.dup2(null, 2)
        try:
            import pybullet  # noqa: F401
        finally:
            try:
                import ctypes

                ctypes.CDLL(None).fflush(None)  # C stdio buffers, while they still go to null
            except (OSError, AttributeError):
                pass
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, null):
            os.close(fd)


_import_pybullet_quietly()

from bullet_cbf import envs as envs  # noqa: E402  (registers the gymnasium ids)
