"""Tests of dualmpc.policies, one module per module."""
