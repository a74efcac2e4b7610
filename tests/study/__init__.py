"""Tests of dualmpc.study."""
