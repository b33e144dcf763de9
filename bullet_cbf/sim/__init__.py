"""The steppable simulation of one trial and what runs inside its tick: scripted events,
the ego's online learning, and the writers of a run's files.  ``Simulation``, ``Agent``
and ``Tick`` are importable from here (``bullet_cbf.sim.Simulation``)."""

from bullet_cbf.sim.agent import OVERRUN_STRIKES, Agent, Hook, Tick
from bullet_cbf.sim.log import ONSETS_KEPT, TrialLog
from bullet_cbf.sim.simulation import Simulation

__all__ = ["ONSETS_KEPT", "OVERRUN_STRIKES", "Agent", "Hook", "Simulation", "Tick", "TrialLog"]
