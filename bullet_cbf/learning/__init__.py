"""Learning a target driver's safety behaviour vector α from (h, ḣ) pairs: Algorithm 2,
online, one sample per tick (:mod:`.algorithm2`), and the fits over whole series of Table I
(:mod:`.fits`).  The public names are importable from here (``bullet_cbf.learning.mse``, ...).

Units follow :mod:`bullet_cbf.cbf`: h scaled by R² [-], ḣ [1/s], H(h) = [h, h³, …] [-],
so α [1/s], the constraint value f = ḣ + α·H [1/s] and the ridge weight r [-].
"""

from bullet_cbf.learning.algorithm2 import (
    DEFAULTS,
    AlphaConfidence,
    AlphaUpdate,
    GateCounts,
    LearningDefaults,
    SequentialAlphaEstimator,
    TargetAlphaLearner,
    UpdateStatus,
    forward_difference_rate,
    mse,
    ridge_solve,
)
from bullet_cbf.learning.fits import (
    METHODS,
    MethodFn,
    fit_algorithm2,
    fit_nbf,
    fit_parametric_cbf,
    run_algorithm2,
)

__all__ = [
    "DEFAULTS",
    "METHODS",
    "AlphaConfidence",
    "AlphaUpdate",
    "GateCounts",
    "LearningDefaults",
    "MethodFn",
    "SequentialAlphaEstimator",
    "TargetAlphaLearner",
    "UpdateStatus",
    "fit_algorithm2",
    "fit_nbf",
    "fit_parametric_cbf",
    "forward_difference_rate",
    "mse",
    "ridge_solve",
    "run_algorithm2",
]
