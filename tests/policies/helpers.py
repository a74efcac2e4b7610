"""Helpers of the policy tests (imported as ``tests.policies.helpers``; conftest holds fixtures only)."""

from __future__ import annotations

import numpy as np

import dualmpc as dm

BUILTIN_KINDS = ("ce", "dual", "dual_clip", "oracle", "ce_excite", "thompson", "dual_horizon", "function")
"""One of each built-in policy (and the dual's clipping mode, and a wrapped plain function)."""


def builtin_policy(kind: str, cost: dm.MPCCost, system: dm.LinearSystem, sigma_w2: float, alpha: float = 1.0):
    """The built-in policy ``kind`` of :data:`BUILTIN_KINDS` for ``cost`` and the true ``system``."""
    if kind == "ce":
        return dm.CEPolicy(cost)
    if kind == "dual":
        return dm.DualPolicy(cost, alpha=alpha, sigma_w2=sigma_w2)
    if kind == "dual_clip":
        return dm.DualPolicy(cost, alpha=alpha, sigma_w2=sigma_w2, nonconvex="clip")
    if kind == "oracle":
        return dm.OraclePolicy(cost, system)
    if kind == "ce_excite":
        return dm.ExcitedCEPolicy(cost, variance=0.25, decay=0.5)
    if kind == "thompson":
        return dm.ThompsonPolicy(cost)
    if kind == "dual_horizon":
        return dm.HorizonDualPolicy(cost, alpha=alpha, sigma_w2=sigma_w2)
    if kind == "function":
        lo, hi = cost.u_min, cost.u_max
        return dm.as_policy(lambda x, b: np.clip(-0.5 * x[..., : cost.m], lo, hi), m=cost.m)
    raise ValueError(kind)


def builtin_policies(cost: dm.MPCCost, system: dm.LinearSystem, sigma_w2: float) -> list:
    """Every policy of :data:`BUILTIN_KINDS`."""
    return [builtin_policy(kind, cost, system, sigma_w2) for kind in BUILTIN_KINDS]
