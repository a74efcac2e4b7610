"""_numba."""
