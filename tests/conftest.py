"""Shared, session-scoped fixtures: the vehicle and the compiled MJX forecast are built once.

Before anything imports JAX: the CPU device count is fixed at two, so that every machine runs
the same code path (the members-split forecast, ``runtime.member_mesh``); and the persistent
compilation cache (with Warp's kernels and matplotlib's cache) goes to one temporary folder of
this session, never to the user's home. The folder is made by the first process that loads
this file (pytest-xdist's controller, or the only one) and inherited by its workers and by the
subprocesses the tests start, and the cache is on from the first compile, so that a program
one of them compiled is loaded, not compiled again, by the others (the same executable:
results are unchanged).
"""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

CPU_DEVICES = 2
os.environ["EMPC_MJ_CPU_DEVICES"] = str(CPU_DEVICES)        # inherited by subprocesses too
_SESSION_CACHE = "EMPC_MJ_TEST_SESSION_CACHE"               # the session's folder, inherited
if not os.environ.get(_SESSION_CACHE):
    os.environ[_SESSION_CACHE] = tempfile.mkdtemp(prefix="empc-mj-test-jax-cache-")
    atexit.register(shutil.rmtree, os.environ[_SESSION_CACHE], ignore_errors=True)
os.environ["EMPC_MJ_CACHE_DIR"] = os.environ[_SESSION_CACHE]
# MuJoCo Warp's kernels and matplotlib's font cache, which default to the user's home, too.
os.environ["WARP_CACHE_PATH"] = os.path.join(os.environ[_SESSION_CACHE], "warp")
os.environ["MPLCONFIGDIR"] = os.path.join(os.environ[_SESSION_CACHE], "matplotlib")

from empc_mj import runtime  # noqa: E402

# As the command line does, before JAX's first computation: the cores as CPU devices and the
# persistent compilation cache.
runtime.use_cpu_cores()
runtime.enable_compilation_cache()

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from empc_mj.forecast import ForecastSpec, make_forecast  # noqa: E402
from empc_mj.model import DEFAULT_MODEL, analyse  # noqa: E402
from empc_mj.runtime import jit  # noqa: E402

assert len(jax.devices("cpu")) == CPU_DEVICES, "JAX started before conftest fixed its devices"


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
    """{0.125: the controller's default forecast}: the fourth-order RK4 over MJX's dynamics at
    0.125 s over the paper's horizon."""
    return {0.125: jit(make_forecast(vehicle, ForecastSpec(0.25, 4, 0.125, integrator="rk4")))}


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


# pytest-xdist hands each worker whole files (``--dist loadfile``), in collection order
# (``--no-loadscope-reorder``, pyproject.toml). The files that take longest start first, so that
# no worker is left alone with a long file at the end; the rest follow in their usual order.
LONGEST_FIRST = ("test_sweep.py", "test_cli.py", "test_integrate.py", "test_forecast.py",
                 "test_models.py", "test_baselines.py", "test_estimation_runs.py",
                 "test_world_runs.py", "test_update.py", "test_estimator.py",
                 "test_closed_loop.py", "test_robust.py", "test_tracking.py",
                 "test_forecast_grid.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(LONGEST_FIRST)))   # stable
