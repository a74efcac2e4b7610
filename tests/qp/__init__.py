"""Tests of dualmpc.qp."""
