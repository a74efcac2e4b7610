"""Policies: the :class:`Policy` protocol, the built-in policies and :func:`check_policy`.

One concept per module:

* :mod:`dualmpc.policies.base`: :class:`MPCCost`, :class:`PolicyResult`, the :class:`Policy`
  protocol, :class:`FunctionPolicy` / :func:`as_policy` and the shared argument checks;
* :mod:`dualmpc.policies.mpc`: CE (eq. (10)), dual (eq. (22)) and oracle MPC, :func:`make_policy`;
* :mod:`dualmpc.policies.constraints`: :class:`MPCConstraints`, state and input-rate constraints of
  those three, hard or soft, and their rows of the condensed QP (``D-CONSTRAINTS``);
* :mod:`dualmpc.policies.exploration`: CE with excitation and Thompson sampling (``D-BASELINES``);
* :mod:`dualmpc.policies.horizon`: the dual MPC with the covariance propagated over the horizon
  (``D-HORIZON-SQP``);
* :mod:`dualmpc.policies.instances`: the dual QP of eq. (22) stand-alone (:func:`dual_qp`) and seeded
  benchmark instances of the paper's system (:func:`paper_dual_qps`);
* :mod:`dualmpc.policies.bayes`: the Bayes-optimal dual controller of the scalar unknown-gain problem (DP);
* :mod:`dualmpc.policies.check`: :func:`check_policy`, the protocol's checks.
"""

from dualmpc.policies.adapt import as_policy
from dualmpc.policies.base import FunctionPolicy, MPCCost, Policy, PolicyResult, is_randomized
from dualmpc.policies.bayes import BayesOptimalPolicy
from dualmpc.policies.check import check_policy
from dualmpc.policies.constraints import MPCConstraints
from dualmpc.policies.exploration import ExcitedCEPolicy, ThompsonPolicy, posterior_sample
from dualmpc.policies.horizon import HorizonDualPolicy, HorizonResult
from dualmpc.policies.instances import DualQP, DualQPSet, dual_qp, paper_dual_qps
from dualmpc.policies.mpc import CEPolicy, DualPolicy, OraclePolicy, make_policy

__all__ = [
    "BayesOptimalPolicy",
    "CEPolicy",
    "DualPolicy",
    "DualQP",
    "DualQPSet",
    "ExcitedCEPolicy",
    "FunctionPolicy",
    "HorizonDualPolicy",
    "HorizonResult",
    "MPCConstraints",
    "MPCCost",
    "OraclePolicy",
    "Policy",
    "PolicyResult",
    "ThompsonPolicy",
    "as_policy",
    "check_policy",
    "dual_qp",
    "is_randomized",
    "make_policy",
    "paper_dual_qps",
    "posterior_sample",
]
