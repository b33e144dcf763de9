"""Template of a controller written from scratch: copy this file, rename the class, edit
``act``.

Name it by its file, in a scenario (a path relative to the scenario file's folder)::

    [[vehicles]]
    id = "ego"
    controller = "my_controller.py:MyController"
    params = { speed = 9.0 }

or on the command line (a path relative to the current folder)::

    bullet-cbf run ramp_merge --controller ego=my_controller.py:MyController

No base class is needed: the simulation drives any object with a callable
``act(observation)``.  The rest is optional and looked up:

* ``__init__(**params)`` — the car's ``params = {…}`` from the scenario, as keyword
  arguments (none when it sets none);
* ``reset(vehicle, seed)`` or ``reset()`` — called once before each trial (a new object is
  built per trial, so ``__init__`` runs once a trial too);
* ``Params``, ``batch_key`` and ``act_batch`` — subclass
  :class:`bullet_cbf.control.Controller` for parameters validated by a pydantic model (an
  unknown or out-of-range parameter is an error at load, naming it), or subclass a
  built-in (:mod:`bullet_cbf.controllers`; ``controllers/idm.py`` is an example).

``act`` is handed a :class:`bullet_cbf.observation.Observation`: the car's own state
(``obs.me``: position, speed, route tangent, curvature speed limit, ...), the *estimated*
states of the cars in sensing range (``obs.others``: {id: Estimate}, never the truth),
its nominal speed, α, safety radius and barrier form, the time and the control period.
It returns the desired speed along the route [m/s] — a float, or a
:class:`bullet_cbf.control.Decision` with extra per-tick log fields.  An exception, a NaN,
or an ``act`` that overruns its time budget (``controller_timeout``) makes the car brake
for that tick; the error is logged in ``summary.json``.

This file is loaded by its path, not as a package: import from ``bullet_cbf.*`` (and
anything else installed) with absolute imports.
"""

from __future__ import annotations

import math


class MyController:
    """Cruise at ``speed`` [m/s] (capped by the curve limit), slowing down in proportion
    when another car is closer than ``gap`` [m]: no safety guarantee, a starting point."""

    def __init__(self, speed: float = 10.0, gap: float = 15.0) -> None:
        self.speed = float(speed)
        self.gap = float(gap)

    def reset(self, vehicle: str, seed: int) -> None:
        """Before each trial: the car this object drives, and the trial's seed (draw any
        randomness from it, e.g. ``random.Random(seed)``, so a trial repeats exactly)."""
        self.vehicle = vehicle

    def act(self, obs) -> float:
        """Desired speed along the route [m/s] for this control tick."""
        me = obs.me
        closest = min(
            (math.dist(est.position, me.position) for est in obs.others.values()),
            default=math.inf,
        )
        speed = min(self.speed, me.speed_limit)
        if closest < self.gap:
            speed *= closest / self.gap
        lo, hi = obs.speed_range
        return min(max(speed, lo), hi)
