"""Tests of dualmpc.results."""
