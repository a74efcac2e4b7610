"""Tests of dualmpc.plots."""
