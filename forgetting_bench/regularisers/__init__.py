"""Knowledge-retention regularisers (SPEC §2): a small base class, one module per method, and the
plain-PyTorch penalty functions they are built on (:mod:`.functional`). They are registered, by
the names a matrix uses, in :data:`forgetting_bench.registry.regularisers`."""

from __future__ import annotations

from forgetting_bench.regularisers.base import (
    NotStartedError,
    PretrainData,
    Regulariser,
    shared_parameters,
)
from forgetting_bench.regularisers.bc import BehaviouralCloning
from forgetting_bench.regularisers.bcel import BCExpertLogLikelihood
from forgetting_bench.regularisers.ewc import EWC
from forgetting_bench.regularisers.functional import (
    CategoricalParams,
    GaussianParams,
    SB3PolicyPath,
    SB3ValuePath,
    categorical_kl,
    diag_gaussian_kl,
    fisher_diagonal,
    kl,
    l2_penalty,
    sb3_dist_params,
    sb3_gaussian_params,
)
from forgetting_bench.regularisers.kl_prior import KLToPrior
from forgetting_bench.regularisers.l2 import L2

__all__ = [
    "EWC",
    "L2",
    "BCExpertLogLikelihood",
    "BehaviouralCloning",
    "CategoricalParams",
    "GaussianParams",
    "KLToPrior",
    "NotStartedError",
    "PretrainData",
    "Regulariser",
    "SB3PolicyPath",
    "SB3ValuePath",
    "categorical_kl",
    "diag_gaussian_kl",
    "fisher_diagonal",
    "kl",
    "l2_penalty",
    "sb3_dist_params",
    "sb3_gaussian_params",
    "shared_parameters",
]
