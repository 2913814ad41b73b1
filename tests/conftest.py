"""Shared fixtures: simulated sessions are cached per test run because they are pure functions of their seed."""

import functools

import numpy as np
import pytest

from megcal_core.simulate import simulate_session


@functools.lru_cache(maxsize=None)
def _session(n_sensors, seed, **kwargs):
    return simulate_session(n_sensors, seed=seed, **kwargs)


@pytest.fixture
def session_306():
    return _session(306, 1)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


# The longest test files, started first: `make test` spreads files over two workers in
# collection order, and a long file taken last would run alone at the end.
LONG_FILES_FIRST = (
    "walkthrough/test_readme.py",
    "test_real_labs.py",
    "web/test_browser.py",
    "service/test_hardening.py",
    "test_blocks_real_labs.py",
)


def pytest_collection_modifyitems(items):
    def rank(item) -> int:
        path = item.path.as_posix()
        return next((i for i, name in enumerate(LONG_FILES_FIRST) if path.endswith("tests/" + name)), len(LONG_FILES_FIRST))

    items.sort(key=rank)  # stable: within a file, and for every other file, the collection order stays
