"""Example of a controller built on a built-in, by import: copy this file and edit it.

``bullet-cbf run roundabout --controller s3=controllers/idm.py:Idm`` runs this file's
:class:`Idm`: the built-in ``idm`` (:mod:`bullet_cbf.controllers.idm`, where the model's
formulas are, once) unchanged.  :class:`PatientIdm` shows the two ways to change a
built-in: other parameters (a nested ``Params`` extending the built-in's) and an
overridden method (``super()`` for the built-in's answer).

This file is loaded by its path, not as a package: import from ``bullet_cbf.*`` with
absolute imports.  ``controllers/template.py`` is a controller written from scratch.
"""

from __future__ import annotations

from pydantic import Field

from bullet_cbf.controllers import Idm as BuiltinIdm
from bullet_cbf.controllers import IdmParams
from bullet_cbf.observation import Observation


class Idm(BuiltinIdm):
    """The built-in IDM as it is (``controllers/idm.py:Idm`` drives as ``idm``)."""


class PatientIdm(BuiltinIdm):
    """IDM with a longer desired headway that ignores leaders farther than ``horizon``."""

    class Params(IdmParams):
        T: float = Field(2.5, gt=0.0, description="Desired time headway [s]")
        horizon: float = Field(60.0, gt=0.0, description="Leaders farther ahead are ignored [m]")

    def leader(self, obs: Observation) -> tuple[float, float] | None:
        lead = super().leader(obs)
        return None if lead is None or lead[0] > self.params.horizon else lead
