"""A stand-in for the MJX forecast, for tests of the machinery around it (the compiled call,
the left-out members' bookkeeping), not of the physics: every MJX forecast costs the suite
10-40 s of XLA compile, this one well under a second.

The stand-in is the vehicle linearised about hover, a double integrator per period:

    a(u) = [F(u - trim) / m ; I^-1 T(u - trim)]     (``Vehicle.allocation``: force F, torque T)
    v_{n+1} = v_n + a(u_n) dt,   x_{n+1} = x_n + v_{n+1} dt       (semi-implicit Euler, dt = T_c)

so each member's terminal state depends on its command through a full-rank map on the wrench,
as the real forecast's does near hover, and the update's gain is well defined. Commands of shape
(E, K, nu) are K knots, knot k over periods [k N / K, (k + 1) N / K).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from empc_mj.state import free_joint_to_state


def linear_forecast(vehicle, spec):
    """``forecast(qpos, qvel, U, phys=None) -> (E, N, 12)``, the hover's double integrator."""
    per_unit = np.vstack([vehicle.allocation[:3] / vehicle.mass,
                          vehicle.allocation[3:] / vehicle.inertia[:, None]])   # (6, nu)
    dt, trim = spec.control_period, np.asarray(vehicle.trim)

    def forecast(qpos, qvel, U, phys=None):
        x0 = free_joint_to_state(qpos[vehicle.qpos_adr:vehicle.qpos_adr + 7],
                                 qvel[vehicle.qvel_adr:vehicle.qvel_adr + 6])     # (12,)
        knots = U if U.ndim == 3 else U[:, None, :]                               # (E, K, nu)
        K = knots.shape[1]
        pos = jnp.broadcast_to(x0[jnp.r_[0:6]], (U.shape[0], 6))
        vel = jnp.broadcast_to(x0[jnp.r_[6:12]], (U.shape[0], 6))
        states = []
        for n in range(spec.periods):
            accel = (knots[:, n * K // spec.periods] - trim) @ jnp.asarray(per_unit.T, U.dtype)
            vel = vel + accel * dt
            pos = pos + vel * dt
            states.append(jnp.concatenate([pos, vel], axis=1))
        return jnp.stack(states, axis=1)                                          # (E, N, 12)
    return forecast


def with_linear_forecast(controller_type):
    """``controller_type`` planning on ``linear_forecast`` (its own compile cache entry, since
    the cache is keyed by the controller's type)."""
    class Linearised(controller_type):
        def _shared(self):
            sh = super()._shared()
            return dataclasses.replace(sh, forecast=linear_forecast(self.vehicle, self.spec))
    Linearised.__name__ = f"Linearised{controller_type.__name__}"
    return Linearised
