"""Tests of dualmpc.model."""
