"""Shared, session-scoped fixtures: the vehicle and the compiled MJX forecast are built once."""

from __future__ import annotations

from empc_mj import runtime

# As the command line does, before JAX's first computation: the cores as CPU devices, at least
# two so that every machine runs the members-split forecast (runtime.member_mesh).
runtime.use_cpu_cores(max(2, runtime.usable_cores()))

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from empc_mj.forecast import ForecastSpec, make_forecast  # noqa: E402
from empc_mj.model import DEFAULT_MODEL, analyse  # noqa: E402
from empc_mj.runtime import jit  # noqa: E402


@pytest.fixture(scope="session")
def vehicle():
    """The paper's quadrotor, models/quadrotor.xml."""
    return analyse(DEFAULT_MODEL)


@pytest.fixture(scope="session")
def forecast_spec():
    """The paper's horizon (4 periods of 0.25 s) on the MJX step's grid, 0.05 s."""
    return ForecastSpec(control_period=0.25, periods=4, max_dt=0.05, integrator="mjx")


@pytest.fixture(scope="session")
def forecast(vehicle, forecast_spec):
    """The jitted MJX forecast with ``mjx.step`` (float32); compiled once, shared."""
    return jax.jit(make_forecast(vehicle, forecast_spec))


@pytest.fixture(scope="session")
def rk4_forecast(vehicle):
    """The controller's default forecast: the fourth-order RK4 over MJX's dynamics at
    0.125 s, and the same at 0.05 s (to compare with C MuJoCo's RK4 on one grid)."""
    return {dt: jit(make_forecast(vehicle, ForecastSpec(0.25, 4, dt, integrator="rk4")))
            for dt in (0.125, 0.05)}


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
