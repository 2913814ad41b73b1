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
