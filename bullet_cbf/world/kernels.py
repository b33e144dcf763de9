"""numba kernel of the per-tick world bookkeeping: where each car is on its route
(:meth:`~bullet_cbf.world.geometry.Path.locate`, :meth:`~bullet_cbf.world.geometry.Path.sample`,
:meth:`~bullet_cbf.world.lowlevel.LowLevel.speed_limit` in one call, 7 µs instead of 22).

The search and the interpolation are the plain functions of
:mod:`bullet_cbf.world.geometry` that the Python methods call, compiled here (one
source, ``fastmath`` off, see :mod:`bullet_cbf.jit`); ``tests/world/test_world_kernels.py``
holds the kernel equal to the methods, bit for bit.  The methods serve where no
simulation runs (building a track, checking a scenario); :func:`warm`, called by
:func:`bullet_cbf.sim.compiled.warm_kernels` when a Simulation is made, compiles or
loads the kernel outside every time budget.
"""

from __future__ import annotations

import numpy as np

from bullet_cbf.jit import kernel
from bullet_cbf.world import geometry

_nearest = kernel(geometry.nearest_on_path)
_sample_index = kernel(geometry.sample_index)
_lerp = kernel(geometry.lerp)
_floor_index = kernel(geometry.floor_index)


@kernel
def follow(xs, ys, zs, hs, ks, gs, ss, ds, length, profile, x, y, s_hint, steps, out):
    """``Path.locate((x, y), s_hint)`` then ``Path.sample(s)`` and the speed limit at s:
    out ← (s, lateral, x, y, z, heading, curvature, grade, limit)."""
    s, lateral = _nearest(xs, ys, ss, ds, x, y, s_hint, steps)
    out[0], out[1] = s, lateral
    j, f = _sample_index(s, length, ds, xs.shape[0])
    out[2], out[3] = _lerp(xs, j, f), _lerp(ys, j, f)
    out[4], out[5] = _lerp(zs, j, f), _lerp(hs, j, f)
    out[6], out[7] = ks[j], gs[j]
    out[8] = profile[_floor_index(s, ds, profile.shape[0])]  # LowLevel.speed_limit(s)


def warm() -> None:
    """Compile (or load) every kernel for the types the tick passes."""
    a = np.zeros(4)
    follow(a, a, a, a, a, a, a, 1.0, 3.0, a, 0.5, 0.0, 0.0, 6, np.empty(9))
