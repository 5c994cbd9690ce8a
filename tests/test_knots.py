"""Control knots: the forecast with K piecewise-constant commands against held-command forecasts
(the same engine, knot by knot), and the warm start's shift."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from empc_mj.sampling import shifted_plan
from empc_mj.state import state_to_free_joint

E = 8       # the shared forecast's members: its compiled path (the stage loop) as flown


def test_knotted_forecast_is_the_held_forecast_knot_by_knot(vehicle, rk4_forecast, rng):
    """Knots (a, b) over the 4 periods: periods 1-2 are a's held forecast; periods 3-4 are b's
    held forecast from where a left the vehicle. Float32 (eps 6e-8) over 8 RK4 steps, with the
    state passed back through Euler angles once: ~1e-6 m, 1e-5 bounds it."""
    forecast = rk4_forecast[0.125]
    qpos, qvel = vehicle.model.qpos0.copy(), np.zeros(vehicle.model.nv)
    trim = np.asarray(vehicle.trim)
    a = trim + 0.3 * rng.normal(size=(E, vehicle.nu))
    b = trim + 0.3 * rng.normal(size=(E, vehicle.nu))
    knotted = np.asarray(forecast(qpos, qvel, jnp.stack([a, b], axis=1)))      # (E, 4, 12)
    held_a = np.asarray(forecast(qpos, qvel, a))                              # (E, 4, 12)
    np.testing.assert_allclose(knotted[:, :2], held_a[:, :2], rtol=0, atol=1e-5)
    for e in (0, 5):           # from member e's state after knot a, all members on its b
        q7, v6 = state_to_free_joint(knotted[e, 1].astype(float))
        q, v = qpos.copy(), qvel.copy()
        q[vehicle.qpos_adr:vehicle.qpos_adr + 7], v[vehicle.qvel_adr:vehicle.qvel_adr + 6] = q7, v6
        held_b = np.asarray(forecast(q, v, np.broadcast_to(b[e], a.shape)))
        np.testing.assert_allclose(knotted[e, 2:], held_b[0, :2], rtol=0, atol=1e-5)
    # equal knots are the held command
    same = np.asarray(forecast(qpos, qvel, jnp.stack([a, a], axis=1)))
    np.testing.assert_allclose(same, held_a, rtol=0, atol=1e-5)


def test_warm_start_shifts_the_plan_by_one_period():
    plan = jnp.asarray([[1.0, 10.0], [2.0, 20.0], [3.0, 30.0], [4.0, 40.0]])   # (K, nu)
    # knots of one period: the next plan starts one knot later, the last held
    np.testing.assert_array_equal(shifted_plan(plan, 1), [[2, 20], [3, 30], [4, 40], [4, 40]])
    # knots of two periods: each new knot covers one period of its old knot and one of the next
    np.testing.assert_allclose(shifted_plan(plan, 2), [[1.5, 15], [2.5, 25], [3.5, 35],
                                                       [4, 40]])
