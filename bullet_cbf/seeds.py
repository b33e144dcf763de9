"""The one seed tree of a trial: every random draw of trial ``seed`` comes from a named
child of ``numpy.random.SeedSequence(seed)``.

==============  ==========================================================
``starts``      the start positions drawn from the scenario's ranges
``sensing``     the sensors' noise, dropouts and latency
``motion``      the N(0, σ_m) motion noise on the drivers' commands
``alpha_table`` the α-table trial's target α and pace-car schedule
==============  ==========================================================

A child depends only on the seed and its name's place here, so adding a stream at the
end leaves the others' draws unchanged.  (A batch derives each trial's seed from the
batch seed and the trial index: :func:`bullet_cbf.batch.trial.trial_seed`.)
"""

from __future__ import annotations

import numpy as np

STREAMS = ("starts", "sensing", "motion", "alpha_table")
"""The named streams, in spawn order (append new ones at the end)."""


def check(seed: object, what: str = "seed") -> int:
    """``seed`` as the int of a trial seed: a whole number >= 0 (a numpy integer too, not
    a bool, a float or text); ValueError naming ``what`` otherwise."""
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"{what}: must be a whole number >= 0, got {seed!r}")
    return int(seed)


def rng(seed: int, stream: str) -> np.random.Generator:
    """The generator of ``stream`` in trial ``seed``'s tree."""
    if stream not in STREAMS:
        raise ValueError(f"unknown random stream '{stream}' (known: {', '.join(STREAMS)})")
    children = np.random.SeedSequence(int(seed)).spawn(len(STREAMS))
    return np.random.default_rng(children[STREAMS.index(stream)])
