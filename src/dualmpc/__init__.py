"""dualmpc: dual model predictive control and the separation principle.

A reference implementation of "The Separation Principle and the Dual--Certainty
Equivalence Gap in Model Predictive Control" (Baltussen et al.): Bayesian linear
regression over ``theta = vec([A B])``, certainty-equivalent, information-weighted dual
and oracle MPC solved as batched box QPs, and the separation and validation metrics.
"""

from __future__ import annotations

import importlib
from typing import Any

from dualmpc._version import __version__
from dualmpc.exceptions import (
    ConfigError,
    DualMPCError,
    InfeasibleError,
    InvalidTypeError,
    NonConvexError,
    NonFiniteError,
    NotPositiveDefiniteError,
    NotSymmetricError,
    OutOfRangeError,
    PolicyCheckError,
    ProblemTooLargeError,
    ShapeError,
    UncertifiedSolutionError,
    UnknownKeywordError,
)
from dualmpc.model.bayes import (
    BayesDPSolution,
    DPGrid,
    ScalarGainProblem,
    refinement_study,
    riccati_cost,
    simulate_bayes_policy,
    solve_bayes_dp,
)
from dualmpc.model.belief import (
    Belief,
    blr_update,
    mahalanobis2,
    mat,
    regressor,
    vec,
)
from dualmpc.model.information import info_weight, max_alpha_hessian, max_alpha_stage, stage_matrix
from dualmpc.model.metrics import (
    covariance_sensitivity,
    cumulative_cost,
    information_gain,
    information_gain_approx,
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
from dualmpc.policies.adapt import as_policy
from dualmpc.policies.base import FunctionPolicy, MPCCost, Policy, PolicyResult, is_randomized
from dualmpc.policies.bayes import BayesOptimalPolicy
from dualmpc.policies.check import check_policy
from dualmpc.policies.constraints import MPCConstraints
from dualmpc.policies.exploration import ExcitedCEPolicy, ThompsonPolicy, posterior_sample
from dualmpc.policies.horizon import HorizonDualPolicy, HorizonResult, horizon_objective, predict_covariances
from dualmpc.policies.mpc import CEPolicy, DualPolicy, OraclePolicy, make_policy
from dualmpc.qp.box import (
    PATH_ACTIVE_SET,
    PATH_BNB,
    PATH_ENUMERATION,
    PATH_FALLBACK,
    STATUS_FAILED,
    STATUS_GAP,
    STATUS_GLOBAL,
    STATUS_OPTIMAL,
    BoxQPSolution,
    BoxQPWorkspace,
    kkt_residual,
    solve_box_qp,
)
from dualmpc.qp.condense import CondensedQP, condense, condense_stages, mpc_cost, predict_states, prediction_matrices

# The study layer (configs, studies, results files, figures, reports, sweeps) is loaded on first use, so that
# ``import dualmpc`` for the core library does not import xarray, matplotlib or Dask.
_LAZY: dict[str, str] = {
    # study
    "StudyConfig": "dualmpc.study.config",
    "load_config": "dualmpc.study.config",
    "paper_config": "dualmpc.study.config",
    "preset_config": "dualmpc.study.config",
    "ALL_METHODS": "dualmpc.study.methods",
    "PAPER_METHODS": "dualmpc.study.methods",
    "run_study": "dualmpc.study.run",
    "evaluate_policy": "dualmpc.study.evaluate",
    # results
    "read_results": "dualmpc.results.io",
    "write_results": "dualmpc.results.io",
    "VARIABLES": "dualmpc.results.schema",
    # analysis
    "evaluate_claims": "dualmpc.analysis.report",
    "render_markdown": "dualmpc.analysis.report",
    "compare_methods": "dualmpc.analysis.report",
    "add_exact_sensitivity": "dualmpc.study.sensitivity",
    "dual_sensitivity": "dualmpc.study.sensitivity",
    "information_totals": "dualmpc.analysis.information",
    # figures
    "save_figures": "dualmpc.plots.paper",
    "save_information_figure": "dualmpc.plots.information",
    # sweeps
    "SweepConfig": "dualmpc.sweep",
    "load_sweep_config": "dualmpc.sweep",
    "alpha_preset": "dualmpc.sweep",
    "run_sweep": "dualmpc.sweep",
    "read_sweep": "dualmpc.sweep",
}


def __getattr__(name: str) -> Any:
    """Load a name of the study layer on first use (PEP 562)."""
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'dualmpc' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)


__all__ = [
    # the study layer (loaded on first use)
    "StudyConfig",
    "load_config",
    "paper_config",
    "preset_config",
    "ALL_METHODS",
    "PAPER_METHODS",
    "run_study",
    "evaluate_policy",
    "read_results",
    "write_results",
    "VARIABLES",
    "evaluate_claims",
    "render_markdown",
    "compare_methods",
    "add_exact_sensitivity",
    "dual_sensitivity",
    "information_totals",
    "save_figures",
    "save_information_figure",
    "SweepConfig",
    "load_sweep_config",
    "alpha_preset",
    "run_sweep",
    "read_sweep",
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
    "STATUS_GAP",
    "STATUS_FAILED",
    "PATH_ACTIVE_SET",
    "PATH_FALLBACK",
    "PATH_ENUMERATION",
    "PATH_BNB",
    # policies
    "check_policy",
    "is_randomized",
    "MPCCost",
    "MPCConstraints",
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
    # the Bayes-optimal dual controller of the scalar unknown-gain problem (dynamic programming)
    "ScalarGainProblem",
    "DPGrid",
    "BayesDPSolution",
    "solve_bayes_dp",
    "riccati_cost",
    "simulate_bayes_policy",
    "refinement_study",
    "BayesOptimalPolicy",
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
    "InfeasibleError",
    "PolicyCheckError",
    "ProblemTooLargeError",
    "UncertifiedSolutionError",
]
