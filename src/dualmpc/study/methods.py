"""The registry of applied methods: which controllers a study can apply, and which backend implements each."""

from __future__ import annotations

__all__ = ["ALL_METHODS", "KERNEL_METHODS", "PAPER_METHODS"]

PAPER_METHODS = ("dual", "ce", "oracle")
"""The paper's applied methods (Algorithm 1)."""
KERNEL_METHODS = (*PAPER_METHODS, "ce_excite", "thompson")
"""The applied methods the compiled kernels implement (``dual_horizon`` runs on numpy)."""
ALL_METHODS = (*KERNEL_METHODS, "dual_horizon")
"""Every applied method a study can run (module docstring)."""
