"""Tests of dualmpc.analysis."""
