"""Tests of the compiled kernels, :mod:`dualmpc._numba`."""
