"""The forecast's grid when a step spans several control periods, and the sixth-order RK6 on
it against the plant (C MuJoCo, RK4 at 5 ms): the speed lever of long steps (BENCHMARKS.md)."""

import numpy as np
import pytest

from empc_mj.bench import forecast_accuracy
from empc_mj.errors import UserError
from empc_mj.forecast import ForecastSpec, make_forecast
from empc_mj.plant import Plant
from empc_mj.runtime import jit
from empc_mj.scenarios import default_config
from empc_mj.state import state_to_free_joint, wrap_error

X0 = np.array([0.3, -0.2, 1.5, 0.2, -0.15, 0.7, 0.8, -0.4, 0.3, 0.3, -0.2, 0.25])  # tilted, moving
MEMBERS = 8     # forecast_accuracy's default: the tests below share one compile per grid


@pytest.fixture(scope="module")
def rk6_forecast(vehicle):
    """RK6 forecasts over the paper's horizon by their step, compiled once each."""
    compiled = {}

    def get(max_dt):
        if max_dt not in compiled:
            spec = ForecastSpec(control_period=0.25, periods=4, max_dt=max_dt, integrator="rk6")
            compiled[max_dt] = spec, jit(make_forecast(vehicle, spec))
        return compiled[max_dt]
    return get


@pytest.mark.parametrize("max_dt, periods, per_step, outputs, substeps, dt", [
    (0.125, 4, 1, 4, 2, 0.125),   # the default: two steps a period, a state every period
    (0.25, 4, 1, 4, 1, 0.25),
    (0.3, 4, 1, 4, 1, 0.25),      # under two periods: one step a period
    (0.5, 4, 2, 2, 1, 0.5),       # two periods a step, states at 0.5 and 1 s
    (0.75, 4, 2, 2, 1, 0.5),      # three periods fit, but 3 does not divide the horizon's 4
    (1.0, 4, 4, 1, 1, 1.0),       # one step over the horizon: the terminal state only
    (5.0, 4, 4, 1, 1, 1.0),       # never beyond the horizon
    (0.5, 3, 1, 3, 1, 0.25),      # 2 does not divide 3: back to one step a period
])
def test_long_steps_span_whole_periods(max_dt, periods, per_step, outputs, substeps, dt):
    spec = ForecastSpec(control_period=0.25, periods=periods, max_dt=max_dt)
    assert (spec.periods_per_step, spec.outputs, spec.substeps) == (per_step, outputs, substeps)
    assert spec.dt == pytest.approx(dt, abs=1e-15)
    assert spec.steps * spec.dt == pytest.approx(spec.horizon, abs=1e-12)


@pytest.mark.parametrize("max_dt, bound, measured", [(1.0, 5e-4, 2.9e-4), (0.5, 2e-5, 6.0e-6)])
def test_rk6_long_steps_against_the_plant(vehicle, rk6_forecast, max_dt, bound, measured):
    """RK6 (float32) from a tilted, moving state with 8 commands off hover, against the plant at
    the horizon: one 1 s step (7 evaluations) and two 0.5 s steps (14 evaluations) within the
    bounds (measured: 2.9e-4 m and 6.0e-6 m; RK4's 16 evaluations at 0.25 s give 7.6e-5 m).
    Eight members run RK6's stages unrolled (the stage loop is checked in test_integrate.py)."""
    spec, forecast = rk6_forecast(max_dt)
    acc = forecast_accuracy(vehicle, spec, forecast, members=MEMBERS)
    print(f"RK6, {spec.steps} step(s) of {spec.dt} s: terminal position error "
          f"{acc['horizon_pos_err_m']:.1e} m (measured {measured:.1e})")
    assert acc["horizon_pos_err_m"] <= bound
    assert np.isfinite(acc["horizon_state_err"])


def test_long_step_states_are_the_step_ends(vehicle, rk6_forecast):
    """Two 0.5 s RK6 steps return two states a member, (E, 2, 12): the first is the state after
    two control periods, the second the horizon's; each within 2e-5 m of the plant there."""
    spec, forecast = rk6_forecast(0.5)
    qpos, qvel = state_to_free_joint(X0)
    U = vehicle.trim + np.random.default_rng(3).uniform(-1.5, 1.5, (MEMBERS, vehicle.nu))
    out = np.asarray(forecast(qpos, qvel, U))
    assert out.shape == (MEMBERS, spec.outputs, 12) == (MEMBERS, 2, 12)
    plant = Plant(vehicle, control_period=0.25)
    for e in range(MEMBERS):
        plant.reset(X0)
        for k in range(spec.periods):
            plant.step(U[e])
            if (k + 1) % spec.periods_per_step == 0:
                d = np.abs(wrap_error(out[e, (k + 1) // spec.periods_per_step - 1]
                                      - plant.state()))
                assert d[:3].max() <= 2e-5, (e, k, d[:3].max())


def test_unknown_integrator_is_one_clear_error():
    with pytest.raises(UserError, match="forecast_integrator must be one of rk4, rk6, mjx"):
        default_config("climb").replace(forecast_integrator="rk5")
