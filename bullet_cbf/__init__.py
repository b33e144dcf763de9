"""bullet_cbf: full-size cars in pybullet, parametric CBF drivers, CMS causality, learned α."""

from __future__ import annotations

from types import ModuleType

__version__ = "0.1.0"


def import_pybullet() -> ModuleType:
    """pybullet, imported with its "pybullet build time: ..." banner (printed by the C
    module on import, to stderr) sent to /dev/null.  The modules that use pybullet import
    it through this; ``import bullet_cbf`` itself stays light (no pybullet)."""
    import os
    import sys

    if "pybullet" in sys.modules:
        return sys.modules["pybullet"]
    for stream in (sys.stdout, sys.stderr):
        if stream is not None:
            stream.flush()
    try:
        saved = [os.dup(1), os.dup(2)]
    except OSError:  # no usable stdout/stderr descriptors: nothing to hide
        import pybullet

        return pybullet
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        os.dup2(null, 2)
        try:
            import pybullet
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
    return sys.modules["pybullet"]


from bullet_cbf import envs as envs  # noqa: E402  (registers the gymnasium ids)
