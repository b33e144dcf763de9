"""The built-in controllers, importable (and so subclassable) like any other class.

=================  ==============================================================
``nominal``        :class:`Nominal` — cruise at the nominal speed (no safety)
``constant``       :class:`Constant` — hold one speed
``scripted``       :class:`Scripted` — a speed schedule over time
``cbf_qp``         :class:`CbfQp` — the surrounding drivers' parametric CBF-QP
``impact_aware``   :class:`ImpactAware` — the ego of the paper's Eq. (7)
``idm``            :class:`Idm` — the Intelligent Driver Model (a car-following baseline)
=================  ==============================================================

A scenario names them by their registered name (:data:`bullet_cbf.control.BUILTIN`:
``controller = "cbf_qp"``) or by import string (``bullet_cbf.controllers:CbfQp``); a user's
own controller may subclass one::

    from bullet_cbf.controllers import CbfQp

    class Cautious(CbfQp):
        def act(self, obs):
            decision = super().act(obs)
            decision.speed = min(decision.speed, 8.0)
            return decision

and is named by its file (``controller = "cautious.py:Cautious"``).  The examples a user
copies are files outside the package, in the shipped ``controllers/`` folder
(``template.py``: a plain class; ``idm.py``: a subclass of :class:`Idm`).

The classes are imported on first use (``from bullet_cbf.controllers import CbfQp``
imports ``cbf_qp`` only): nothing here runs until a controller is named, and
``import bullet_cbf`` never imports this package.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from bullet_cbf.controllers.cbf_qp import CbfQp, CbfQpParams
    from bullet_cbf.controllers.constant import Constant, Scripted
    from bullet_cbf.controllers.idm import Idm, IdmParams
    from bullet_cbf.controllers.impact_aware import ImpactAware, ImpactAwareParams
    from bullet_cbf.controllers.nominal import Nominal

_LAZY = {
    "CbfQp": "cbf_qp",
    "CbfQpParams": "cbf_qp",
    "Constant": "constant",
    "Idm": "idm",
    "IdmParams": "idm",
    "ImpactAware": "impact_aware",
    "ImpactAwareParams": "impact_aware",
    "Nominal": "nominal",
    "Scripted": "constant",
}
"""Public names → their modules in this package, imported on first use."""

__all__ = [
    "CbfQp",
    "CbfQpParams",
    "Constant",
    "Idm",
    "IdmParams",
    "ImpactAware",
    "ImpactAwareParams",
    "Nominal",
    "Scripted",
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
