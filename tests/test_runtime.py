"""Tests of :mod:`dualmpc._runtime`: the thread count and its environment variable, run_split's argument check."""

from __future__ import annotations

import pytest

from dualmpc._runtime import available_memory, default_threads, run_split
from dualmpc.exceptions import ConfigError, OutOfRangeError


@pytest.mark.parametrize(
    ("value", "found"), [("two", "found 'two'"), ("1.5", "found '1.5'"), ("0", "found 0"), ("-3", "found -3")]
)
def test_a_bad_dualmpc_threads_is_a_config_error_naming_it(monkeypatch, value, found):
    monkeypatch.setenv("DUALMPC_THREADS", value)
    with pytest.raises(ConfigError) as info:
        default_threads()
    assert str(info.value) == f"DUALMPC_THREADS: expected a positive integer, {found}"


def test_dualmpc_threads_sets_the_thread_count(monkeypatch):
    monkeypatch.setenv("DUALMPC_THREADS", "3")
    assert default_threads() == 3
    monkeypatch.setenv("DUALMPC_THREADS", "")  # empty: as if unset
    assert default_threads() >= 1


@pytest.mark.parametrize("threads", [0, -1, 1.5, True])
def test_run_split_refuses_a_thread_count_below_one_instead_of_clamping_it(threads):
    with pytest.raises(OutOfRangeError, match=r"^threads: expected an integer >= 1, found "):
        run_split(lambda a, b: None, 10, threads)


def test_available_memory_is_a_positive_byte_count():
    have = available_memory()
    assert have is None or have > 0
