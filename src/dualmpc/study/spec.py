"""What the learning closed loop needs besides the noise: the system, the MPC cost, the prior and the options."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dualmpc._codes import BNB_NODE_LIMIT, DIVERGENCE_BOUND
from dualmpc.model.systems import LinearSystem
from dualmpc.policies.base import MPCCost
from dualmpc.policies.constraints import MPCConstraints

__all__ = ["LearningSpec"]

F64 = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class LearningSpec:
    """Everything the learning closed loop needs besides the noise."""

    system: LinearSystem
    cost: MPCCost
    theta0: F64
    Sigma0: F64
    x0: F64
    alpha: float
    eps: float
    methods: tuple[str, ...] = ("dual", "ce", "oracle")
    belief_form: str = "covariance"
    nonconvex: str = "global"
    excitation_var: float = 0.25
    excitation_decay: float = 0.0
    horizon_max_iter: int = 50
    horizon_tol: float = 1e-8
    divergence_bound: float = DIVERGENCE_BOUND
    """Episodes whose state leaves ``max_i |x_t[i]| <= divergence_bound`` are stopped (D-DIVERGENCE)."""
    true_model: str = "fixed"
    """``"fixed"``: the system's model in every episode; ``"prior"``: drawn per episode (``draws["true_theta"]``)."""
    bayes_policy: Any = None
    """The DP policy of ``bayes_optimal`` (:class:`~dualmpc.policies.bayes.BayesOptimalPolicy`), when applied."""
    node_limit: int = BNB_NODE_LIMIT
    """Branch-and-bound nodes per non-convex dual QP above the enumeration size (D-GLOBAL-BNB)."""
    constraints: MPCConstraints | None = None
    """State and input-rate constraints of every MPC solve of the loop (D-CONSTRAINTS); None: the box QPs only."""
    u_init: F64 | None = None
    """``u_{-1}`` of the rate limits at ``t = 0`` for every method and episode, shape (m,); None: zeros."""
