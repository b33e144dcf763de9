"""The one place that compiles the tick's numba kernels (:mod:`bullet_cbf.jit`): their
modules are imported here and at the top of the modules that call them; the compiling
(or loading from numba's disk cache) happens when a :class:`~bullet_cbf.sim.Simulation`
is made.  The trackers' and CMS's kernels (:mod:`bullet_cbf.perception.kernels`,
:mod:`bullet_cbf.causality.kernels`) compile on their first call, which no controller's
time budget contains."""

from __future__ import annotations

from bullet_cbf import backup_kernels, cbf_kernels
from bullet_cbf.world import kernels as world_kernels

_WARM = [cbf_kernels.warm, backup_kernels.warm, world_kernels.warm]
"""The warm-ups of the tick's kernel modules, each run once per process."""


def warm_kernels() -> None:
    """Compile (or load from numba's disk cache) every kernel of the tick for the types
    it passes: the one place that does, when a :class:`Simulation` is made, so that no
    compilation happens inside a controller's time budget on the first tick (where it
    would run out the budget on a cold cache and make the first run of a machine differ
    from the next).  Later calls do nothing."""
    while _WARM:
        _WARM.pop(0)()
