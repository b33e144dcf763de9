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


def _register_envs_when_gymnasium_loads() -> None:
    """``import bullet_cbf`` registers the gymnasium ids (:data:`bullet_cbf.envs.ENV_IDS`)
    without importing gymnasium, which costs a batch worker ~0.2 s it never uses:
    the ids are registered now if gymnasium is loaded, else right after it loads
    (an import hook that removes itself), so ``import bullet_cbf`` then
    ``gymnasium.make("bullet_cbf/...")`` works in either order."""
    import importlib
    import importlib.util
    import sys

    if "gymnasium" in sys.modules:
        importlib.import_module("bullet_cbf.envs")
        return

    class AfterGymnasium:  # a meta path finder (importlib.abc costs 50 ms to import)
        def find_spec(self, name, path, target=None):
            if name != "gymnasium":
                return None
            sys.meta_path.remove(self)
            spec = importlib.util.find_spec(name)  # by the finders after this one
            if spec is not None and spec.loader is not None:
                run = spec.loader.exec_module

                def exec_module(module):
                    run(module)
                    importlib.import_module("bullet_cbf.envs")  # registers the ids

                spec.loader.exec_module = exec_module  # this spec's own loader object
            return spec

    if not any(type(f).__name__ == "AfterGymnasium" for f in sys.meta_path):
        sys.meta_path.insert(0, AfterGymnasium())


def __getattr__(name: str) -> ModuleType:
    if name == "envs":  # `bullet_cbf.envs` without importing it first
        import importlib

        return importlib.import_module("bullet_cbf.envs")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


_register_envs_when_gymnasium_loads()
