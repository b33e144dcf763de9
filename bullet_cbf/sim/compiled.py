"""The one place that prepares a process for simulations: it compiles the tick's numba
kernels (:mod:`bullet_cbf.jit`; their modules are imported here and at the top of the
modules that call them; the compiling, or loading from numba's disk cache, happens when
the first :class:`~bullet_cbf.sim.Simulation` is made), and freezes the long-lived heap
once (:func:`freeze_heap_once`).  The trackers' and CMS's kernels
(:mod:`bullet_cbf.perception.kernels`, :mod:`bullet_cbf.causality.kernels`) compile on
their first call, which no controller's time budget contains."""

from __future__ import annotations

import gc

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


_heap_frozen = False


def freeze_heap_once() -> None:
    """Keep the process's long-lived objects (the libraries, numba's registries and
    kernels, loaded before the first trial is built) out of the cyclic garbage
    collector's scans, once per process: a full scan of that heap costs ~60 µs per tick
    in the trackers and 60–85 ms per collection.  The trials' own objects are never
    frozen, so they are collected as usual (a cycle a hook makes with its simulation
    included), and a trial's build pays no full collection (an env reset on idle cores:
    90 → 35 ms on RampMerge-v0, 116 → 52 ms on Roundabout-v0; ``docs/benchmarks.md``).
    ``Simulation.__new__`` calls it before the object exists, so no simulation is ever
    frozen."""
    global _heap_frozen
    if not _heap_frozen:
        gc.collect()
        gc.freeze()
        _heap_frozen = True
