"""Forecasts that blow up: such members are left out of the cycle's update and counted, the
command stays finite, and a run stops as diverged once fewer than half the members remain."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from empc_mj.baselines.mppi import MPPI, MPPIParams
from empc_mj.controller import EMPC, EMPCParams
from empc_mj.cycle_call import CycleInfo
from empc_mj.forecast import ForecastSpec
from empc_mj.scenarios import default_config
from empc_mj.simulate import simulate
from empc_mj.state import state_to_free_joint

from standin import with_linear_forecast

SPEC = ForecastSpec(0.25, 4, 0.125)
POISONED = (0, 5, 11)          # members whose forecast turns NaN, +inf, -inf


def poisoned(controller_type):
    """``controller_type`` on the stand-in forecast (``standin.py``: what is checked here is the
    bookkeeping around the forecast) whose forecasts of members ``POISONED`` are not finite."""
    class Poisoned(with_linear_forecast(controller_type)):
        def _shared(self):
            sh = super()._shared()

            def forecast(qpos, qvel, U, phys=None):
                Z = sh.forecast(qpos, qvel, U, phys)                 # (E, N, 12)
                Z = Z.at[POISONED[0]].set(jnp.nan).at[POISONED[1], -1, 3].set(jnp.inf)
                return Z.at[POISONED[2], :, 8].set(-jnp.inf)
            return dataclasses.replace(sh, forecast=forecast)
    return Poisoned


def start():
    qpos, qvel = state_to_free_joint(np.r_[0, 0, 1, 0.05, -0.05, 0.2, np.zeros(6)])
    return qpos, qvel, np.r_[1.0, 1.0, 1.0, np.zeros(9)], jax.random.key(0)


def test_poisoned_members_are_left_out_and_the_command_stays_finite(vehicle):
    """The everyday program's command is NaN (the gain mixes every member); ``step`` then runs
    the cycle again in the program that leaves the three out: a finite command and state, the
    count, and the forecast mean and gain-health Gram matrix over the kept members."""
    qpos, qvel, goal, key = start()
    ctl = poisoned(EMPC)(vehicle, SPEC, EMPCParams(ensemble=16))
    everyday = ctl._cycle(ctl.init(), qpos, qvel, goal, key)
    assert not np.all(np.isfinite(everyday[0]))
    ctrl, state, info = ctl.step(ctl.init(), qpos, qvel, goal, key)
    assert np.all(np.isfinite(ctrl)) and np.all(np.isfinite(state.center))
    assert info.dropped_members == len(POISONED)
    assert np.all(np.isfinite(info.forecast_mean)) and np.isfinite(info.weakest_singular)
    assert np.all((ctrl >= vehicle.ctrl_lo) & (ctrl <= vehicle.ctrl_hi))


def test_a_baseline_counts_its_lost_members_in_the_same_second_program(vehicle):
    """MPPI gives a member whose cost is not finite zero weight by itself, so its everyday
    command stays finite; but its forecast mean is not, and the second program counts the
    members and takes the mean over the others, as EMPC's does. One pass, so that the poisoned
    members are those of the one forecast (each pass's forecast would lose its own)."""
    qpos, qvel, goal, key = start()
    ctl = poisoned(MPPI)(vehicle, SPEC, MPPIParams(ensemble=16, iterations=1))
    everyday = ctl._cycle(ctl.init(), qpos, qvel, goal, key)
    assert np.all(np.isfinite(everyday[0])) and not np.all(np.isfinite(everyday[2].forecast_mean))
    ctrl, state, info = ctl.step(ctl.init(), qpos, qvel, goal, key)
    np.testing.assert_array_equal(ctrl, everyday[0])       # the same weights: the same command
    assert info.dropped_members == len(POISONED) and np.all(np.isfinite(info.forecast_mean))


class HalfLost:
    """A controller whose forecasts fail for more than half its members from cycle 3 on."""
    rollouts_per_cycle = 10

    def __init__(self, vehicle):
        self.trim = np.asarray(vehicle.trim)

    def init(self):
        return None

    def step(self, state, qpos, qvel, goal, key, index=0):
        info = CycleInfo(posterior_std=np.zeros_like(self.trim), prior_sigma=0.01,
                         forecast_pos=np.zeros((10, 3)), forecast_mean=np.zeros(12),
                         dropped_members=6 if index >= 3 else 1)
        return self.trim, state, info


def test_a_run_stops_as_diverged_when_most_members_are_lost(vehicle):
    config = dataclasses.replace(default_config("climb"), duration=2.0, record=False,
                                 figures=False).validated()
    result = simulate(config, vehicle=vehicle, controller=HalfLost(vehicle))
    assert result.status == "diverged" and "6 of 10 forecasts were not finite" in result.message
    assert list(result.trajectory.dropped_members) == [1, 1, 1]   # the rows before the stop
