"""Shared, session-scoped fixtures: the vehicle and the compiled MJX forecast are built once."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from empc_mj.forecast import ForecastSpec, make_forecast
from empc_mj.model import DEFAULT_MODEL, analyse


@pytest.fixture(scope="session")
def vehicle():
    """The paper's quadrotor, models/quadrotor.xml."""
    return analyse(DEFAULT_MODEL)


@pytest.fixture(scope="session")
def forecast_spec():
    """The paper's horizon: 4 periods of 0.25 s, forecast integrated at the default 0.05 s."""
    return ForecastSpec(control_period=0.25, periods=4, max_dt=0.05)


@pytest.fixture(scope="session")
def forecast(vehicle, forecast_spec):
    """The jitted MJX forecast (float32); compiled on first call, shared by every test."""
    return jax.jit(make_forecast(vehicle, forecast_spec))


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
