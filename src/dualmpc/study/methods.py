"""The registry of applied methods: which controllers a study can apply, and which backend implements each."""

from __future__ import annotations

from collections.abc import Iterable

from dualmpc.exceptions import ConfigError

__all__ = [
    "ALL_METHODS",
    "CONSTRAINED_METHODS",
    "GENERAL_METHODS",
    "KERNEL_METHODS",
    "PAPER_METHODS",
    "check_constrained_methods",
]

PAPER_METHODS = ("dual", "ce", "oracle")
"""The paper's applied methods (Algorithm 1)."""
KERNEL_METHODS = (*PAPER_METHODS, "ce_excite", "thompson")
"""The applied methods the compiled kernels implement (``dual_horizon`` and ``bayes_optimal`` run on numpy)."""
GENERAL_METHODS = (*KERNEL_METHODS, "dual_horizon")
"""The applied methods for any system (``dualmpc paper --methods all`` adds ``bayes_optimal`` where it applies)."""
ALL_METHODS = (*GENERAL_METHODS, "bayes_optimal")
"""Every applied method a study can run; ``bayes_optimal`` (the DP yardstick, :mod:`dualmpc.study.bayes`) and
``dual_horizon`` run on numpy."""
CONSTRAINED_METHODS = (*PAPER_METHODS, "ce_excite", "thompson")
"""The applied methods that take state and rate constraints (numpy path; ``dual_horizon`` and ``bayes_optimal`` do
not yet)."""


def check_constrained_methods(methods: Iterable[str], *, sensitivity: bool = False) -> None:
    """Refuse what a study with constraints does not support yet: ``dual_horizon``, ``bayes_optimal``, ``G_exact``.

    Raises
    ------
    ConfigError
        Naming ``constraints`` and ``study.methods`` (or ``study.sensitivity``), and what is supported.
    """
    bad = [mth for mth in methods if mth not in CONSTRAINED_METHODS]
    if bad:
        raise ConfigError(
            f"constraints, study.methods: expected applied methods that take constraints "
            f"({', '.join(CONSTRAINED_METHODS)}) in a study with constraints, found {bad}; dual_horizon and "
            "bayes_optimal take no constraints yet: leave them out, or drop the [constraints] section"
        )
    if sensitivity:
        raise ConfigError(
            "constraints, study.sensitivity: expected study.sensitivity = false in a study with constraints "
            "(G_exact differentiates the box QP, not the constrained one), found true"
        )
