"""Tests of :mod:`dualmpc.sweep`, one file per module of the subpackage."""
