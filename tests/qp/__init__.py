"""Tests of :mod:`dualmpc.qp`."""
