"""The trial's record: one owner that the car loop, the event engine and the contact check
report to, through its verbs; ``summary.json``'s lists and per-car counters are read from
it (:func:`bullet_cbf.sim.record.summary`).  What is computed from the states (min h,
deadlock, TTC, PET) is :class:`bullet_cbf.metrics.TrialMetrics`'s."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

ONSETS_KEPT = 200
"""Infeasibility onsets listed in ``summary.json`` per trial (the count is never capped)."""
ERRORS_KEPT = 100
"""Controller errors listed in ``summary.json`` per trial (each car counts all of its own)."""


@dataclass
class CarRecord:
    """One car's counters over the trial (``summary.json``'s per-car entries); the car
    (:class:`~bullet_cbf.sim.agent.Agent`) reads them, :class:`TrialLog` writes them."""

    infeasible_steps: int = 0
    """Ticks at which its QP was infeasible or its controller failed (the car braked)."""
    emergency_brakes: int = 0
    """Onsets of such episodes (a tick infeasible after one that was not)."""
    override_steps: int = 0
    """Ticks at which the ``brake`` form overrode the behaviour rows (:mod:`bullet_cbf.backup`)."""
    certificate_violations: int = 0
    """Ticks at which even the brake failed a ``brake`` certificate (h_c < 0)."""
    completed: float | None = None
    """When it reached its goal [s] (None: not yet)."""
    off_road: bool = False
    """It has left the road."""


class TrialLog:
    """What happened in one trial, in the order it happened."""

    def __init__(self) -> None:
        self.cars: dict[str, CarRecord] = {}
        """Each car's counters, by id (:meth:`car` adds one)."""
        self.events: list[dict[str, Any]] = []
        """Scripted events as they fire, their expiries, cars leaving the road."""
        self.collisions: list[dict[str, Any]] = []
        """Contacts between cars that were not touching a tick before."""
        self.controller_errors: list[dict[str, Any]] = []
        """The first :data:`ERRORS_KEPT` controller failures (the car braked)."""
        self.infeasible_onsets: list[dict[str, Any]] = []
        """The first :data:`ONSETS_KEPT` ticks at which a car's QP became infeasible."""
        self.min_distance = math.inf
        """Closest approach of two cars' centres so far [m]."""
        self.min_distance_pair: tuple[str, str] | None = None
        self.stop_reason: str | None = None
        """Why the trial ended early (an ``end_trial`` event or a strike), else None."""
        self._touching: set[tuple[str, str]] = set()

    def car(self, vehicle: str) -> CarRecord:
        """The record of ``vehicle`` (made at its first call)."""
        return self.cars.setdefault(vehicle, CarRecord())

    def decided(
        self, t: float, vehicle: str, infeasible: bool, onset: bool, override: bool, violation: bool
    ) -> None:
        """``vehicle``'s decision this tick: infeasible (``onset``: after a feasible tick),
        the brake form's override and certificate violation."""
        rec = self.cars[vehicle]
        if infeasible:
            rec.infeasible_steps += 1
            if onset:
                rec.emergency_brakes += 1
                self.infeasible_onset(t, vehicle)
        rec.override_steps += override
        rec.certificate_violations += violation

    def completed(self, t: float, vehicle: str) -> None:
        """``vehicle`` reached its goal at t (the first call counts)."""
        rec = self.cars[vehicle]
        if rec.completed is None:
            rec.completed = t

    def left_road(self, t: float, vehicle: str) -> None:
        """``vehicle`` left the road at t: recorded once, as an ``off_road`` event."""
        rec = self.cars[vehicle]
        if not rec.off_road:
            rec.off_road = True
            self.event({"t": t, "event": "off_road", "vehicle": vehicle})

    def event(self, entry: dict[str, Any]) -> None:
        self.events.append(entry)

    def controller_error(self, entry: dict[str, Any]) -> None:
        if len(self.controller_errors) < ERRORS_KEPT:
            self.controller_errors.append(entry)

    def infeasible_onset(self, t: float, vehicle: str) -> None:
        if len(self.infeasible_onsets) < ONSETS_KEPT:
            self.infeasible_onsets.append({"t": round(t, 4), "vehicle": vehicle})

    def contacts(self, found: Sequence[Any]) -> list[dict[str, Any]]:
        """This tick's contacts ``found`` (``.t``, ``.a``, ``.b``, ``.impulse``): the new
        collisions among them (pairs that were not touching a tick ago), recorded."""
        new = []
        for c in found:
            if (c.a, c.b) not in self._touching:
                ev = {"t": round(c.t, 4), "a": c.a, "b": c.b, "impulse": round(c.impulse, 3)}
                self.collisions.append(ev)
                new.append(ev)
        self._touching = {(c.a, c.b) for c in found}
        return new

    def distance(self, d: float, pair: tuple[str, str]) -> None:
        """This tick's closest pair of centres, ``d`` [m] apart."""
        if d < self.min_distance:
            self.min_distance, self.min_distance_pair = float(d), pair

    def stop(self, reason: str) -> None:
        """The first reason given ends the trial."""
        if self.stop_reason is None:
            self.stop_reason = reason
