"""The registry of applied methods: which controllers a study can apply, and which backend implements each."""

from __future__ import annotations

__all__ = ["ALL_METHODS", "GENERAL_METHODS", "KERNEL_METHODS", "PAPER_METHODS"]

PAPER_METHODS = ("dual", "ce", "oracle")
"""The paper's applied methods (Algorithm 1)."""
KERNEL_METHODS = (*PAPER_METHODS, "ce_excite", "thompson")
"""The applied methods the compiled kernels implement (``dual_horizon`` and ``bayes_optimal`` run on numpy)."""
GENERAL_METHODS = (*KERNEL_METHODS, "dual_horizon")
"""The applied methods for any system (``dualmpc paper --methods all`` adds ``bayes_optimal`` where it applies)."""
ALL_METHODS = (*GENERAL_METHODS, "bayes_optimal")
"""Every applied method a study can run; ``bayes_optimal`` (the DP yardstick, :mod:`dualmpc.study.bayes`) and
``dual_horizon`` run on numpy."""
