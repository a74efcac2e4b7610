"""dualmpc: dual model predictive control and the separation principle.

A reference implementation of "The Separation Principle and the Dual--Certainty
Equivalence Gap in Model Predictive Control" (Baltussen et al.): Bayesian linear
regression over ``theta = vec([A B])``, certainty-equivalent, information-weighted dual
and oracle MPC solved as batched box QPs, and the separation and validation metrics.
"""

from __future__ import annotations

from dualmpc._version import __version__
from dualmpc.exceptions import (
    ConfigError,
    DualMPCError,
    InvalidTypeError,
    NonConvexError,
    NonFiniteError,
    NotPositiveDefiniteError,
    NotSymmetricError,
    OutOfRangeError,
    ProblemTooLargeError,
    ShapeError,
    UncertifiedSolutionError,
    UnknownKeywordError,
)
from dualmpc.model.belief import (
    Belief,
    blr_update,
    information_gain,
    information_gain_approx,
    mahalanobis2,
    mat,
    regressor,
    vec,
)
from dualmpc.model.information import info_weight, max_alpha_hessian, max_alpha_stage, stage_matrix
from dualmpc.model.metrics import (
    covariance_sensitivity,
    cumulative_cost,
    model_error,
    oracle_mismatch,
    separation_gap,
    stage_cost,
    trace_cov,
)
from dualmpc.model.systems import (
    SYSTEMS,
    Benchmark,
    LinearSystem,
    double_integrator,
    mass_spring_damper,
    scalar_unstable,
    two_input,
)
from dualmpc.policies.base import FunctionPolicy, MPCCost, Policy, PolicyResult, as_policy
from dualmpc.policies.exploration import ExcitedCEPolicy, ThompsonPolicy, posterior_sample
from dualmpc.policies.horizon import HorizonDualPolicy, HorizonResult, horizon_objective, predict_covariances
from dualmpc.policies.mpc import CEPolicy, DualPolicy, OraclePolicy, make_policy
from dualmpc.qp.box import (
    PATH_ACTIVE_SET,
    PATH_ENUMERATION,
    PATH_FALLBACK,
    STATUS_FAILED,
    STATUS_GLOBAL,
    STATUS_OPTIMAL,
    BoxQPSolution,
    BoxQPWorkspace,
    kkt_residual,
    solve_box_qp,
)
from dualmpc.qp.condense import CondensedQP, condense, condense_stages, mpc_cost, predict_states, prediction_matrices

__all__ = [
    "__version__",
    # systems
    "LinearSystem",
    "double_integrator",
    "scalar_unstable",
    "two_input",
    "mass_spring_damper",
    "Benchmark",
    "SYSTEMS",
    # belief
    "Belief",
    "blr_update",
    "information_gain",
    "information_gain_approx",
    "mahalanobis2",
    "mat",
    "vec",
    "regressor",
    # information
    "info_weight",
    "stage_matrix",
    "max_alpha_stage",
    "max_alpha_hessian",
    # condensing
    "CondensedQP",
    "condense",
    "condense_stages",
    "prediction_matrices",
    "predict_states",
    "mpc_cost",
    # box QP
    "BoxQPSolution",
    "solve_box_qp",
    "BoxQPWorkspace",
    "kkt_residual",
    "STATUS_OPTIMAL",
    "STATUS_GLOBAL",
    "STATUS_FAILED",
    "PATH_ACTIVE_SET",
    "PATH_FALLBACK",
    "PATH_ENUMERATION",
    # policies
    "MPCCost",
    "Policy",
    "PolicyResult",
    "CEPolicy",
    "DualPolicy",
    "OraclePolicy",
    "FunctionPolicy",
    "as_policy",
    "make_policy",
    # exploration baselines and the covariance-propagated dual MPC
    "ExcitedCEPolicy",
    "ThompsonPolicy",
    "posterior_sample",
    "HorizonDualPolicy",
    "HorizonResult",
    "horizon_objective",
    "predict_covariances",
    # metrics
    "separation_gap",
    "covariance_sensitivity",
    "model_error",
    "oracle_mismatch",
    "stage_cost",
    "cumulative_cost",
    "trace_cov",
    # exceptions
    "DualMPCError",
    "ShapeError",
    "NonFiniteError",
    "NotSymmetricError",
    "NotPositiveDefiniteError",
    "OutOfRangeError",
    "InvalidTypeError",
    "UnknownKeywordError",
    "ConfigError",
    "NonConvexError",
    "ProblemTooLargeError",
    "UncertifiedSolutionError",
]
