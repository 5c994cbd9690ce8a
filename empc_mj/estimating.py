"""A controller planning from the ensemble filter's posterior: estimation and control in one
compiled call per cycle.

Each cycle, given the measurement y_k (in the call's qpos/qvel slots, the free joint at y_k):

1. forecast: the filter's last posterior over one period with the command that was applied,
   each member with its own parameters
   (``ensemble_model.forecast``); on the first cycle, the prior ensemble drawn around y_k,
   which the host draws before the call (``first_prior``), so that the draw's QR factorisation
   is not in every cycle's program;
2. analyse: the ETKF update on y_k (``estimator.analyse``), giving the posterior and the NIS;
3. control: the controller's own cycle from the posterior mean state, its forecast member e
   carrying parameter member e mod E_f (``forecast.make_forecast(parametric=True)``), so that
   the gain is taken over the parameter posterior, not one guess.

The filter's ensemble rides in the controller's state (``EstimatingState``), through the host
with the command, as every controller's state does (``cycle_call.jit_cycle``). A controller that
plans on the host (NMPC) runs steps 1 and 2 alone in a jitted call of their own
(``host_filter``) and plans from the same posterior.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .ensemble_model import EnsembleState, forecast, init, make_member_step, physical
from .estimation_settings import EstimationSettings
from .estimator import analyse, ensemble_mean, parameter_stats
from .integrate import TABLEAUS
from .model import Vehicle
from .state import free_joint_to_state, state_to_free_joint


FILTER_STREAM = 0x0E5F   # folded into the cycle's key for the filter's own draws


class EstimatingState(NamedTuple):
    control: object        # the controller's own state (``ControllerState``)
    members: jax.Array     # (E_f, 12) the filter's posterior members at the last cycle
    theta: jax.Array       # (E_f, P) their parameters
    started: jax.Array     # () 0 before the first analysis, then 1
    applied: jax.Array     # (nu,) the command the plant flew since the last cycle


class Estimate(NamedTuple):
    """What a cycle's analysis gives the run (``CycleInfo.estimate``)."""
    state: jax.Array       # (12,) the posterior mean state
    params: jax.Array      # (P,) the parameters' posterior mean
    params_std: jax.Array  # (P,) and their spread
    nis: jax.Array         # () the normalised innovation squared of this analysis


def initial_state(control_state, settings: EstimationSettings, members: int):
    """The state before the first cycle: the filter's ensemble is drawn on the first analysis."""
    P = len(settings.params.columns)
    center = np.asarray(control_state.center)          # (nu,), or (K, nu) with control knots
    first = center if center.ndim == 1 else center[0]
    return EstimatingState(control_state, np.zeros((members, 12), center.dtype),
                           np.zeros((members, P), center.dtype), np.zeros((), center.dtype),
                           first.copy())


def filter_keys(key):
    """(k_init, k_walk) of a cycle's key. The controller keeps the cycle's key, so that with a
    perfect estimate it draws what it draws without a filter; the filter's draws come from a
    key folded off it."""
    return jax.random.split(jax.random.fold_in(key, FILTER_STREAM))


def first_prior(settings: EstimationSettings, members: int) -> Callable:
    """``draw(state: EstimatingState, y (12,), key, index) -> state``, called on the host ahead
    of a cycle (a controller's ``step``): before the first cycle (``state.started`` 0), the
    filter's prior ensemble drawn around the measurement y (unobserved variables at rest) with
    the first cycle's key, ``fold_in(key, index)``, in a jitted program of its own
    (``draw.program``); a started state comes back as it is."""
    params, m = settings.params, settings.observed

    @jax.jit
    def fresh(y, key, index):
        k_init, _ = filter_keys(jax.random.fold_in(key, index))
        return init(params, jnp.where(jnp.arange(12) < m, y, 0.0), k_init, members)

    def draw(state, y, key, index):
        if np.asarray(state.started) > 0:
            return state
        prior = fresh(jnp.asarray(y, state.members.dtype), key, np.uint32(index))
        return state._replace(members=np.asarray(prior.members), theta=np.asarray(prior.theta))

    draw.program = fresh
    return draw


def measured_state(vehicle: Vehicle) -> Callable:
    """``y(qpos, qvel) -> (12,)``, jitted: the measured state as the cycle reads it from its
    float32 inputs, for ``first_prior`` ahead of the first cycle."""
    qa, va = vehicle.qpos_adr, vehicle.qvel_adr
    dtype = jnp.result_type(float)

    @jax.jit
    def y(qpos, qvel):
        return free_joint_to_state(qpos[qa:qa + 7], qvel[va:va + 6])

    return lambda qpos, qvel: y(np.asarray(qpos, dtype), np.asarray(qvel, dtype))


def filter_update(vehicle: Vehicle, settings: EstimationSettings, control_period: float,
                  max_dt: float, integrator: str, members: int) -> Callable:
    """``update(state, y, key) -> (posterior EnsembleState, nis, x_mean (12,), theta_mean (P,))``
    for the filter's part of a cycle (steps 1 and 2 of the module docstring): ``state`` is an
    ``EstimatingState`` (its ``control`` unread), y (12,) the measured state, ``key`` the
    cycle's, from which the filter folds its own."""
    params, m = settings.params, settings.observed
    step = make_member_step(vehicle, control_period, min(max_dt, control_period),
                            integrator if integrator in TABLEAUS else "rk4")
    r = np.asarray(settings.obs_noise, float)                  # (m,)

    def update(state, y, key):
        _, k_walk = filter_keys(key)
        # on the first cycle the state holds the prior itself (``first_prior``)
        last = EnsembleState(state.members, state.theta)
        moved = forecast(last, state.applied, k_walk, step, params, control_period)
        prior = jax.tree.map(lambda a, b: jnp.where(state.started > 0, a, b), moved, last)
        post, nis = analyse(prior, y[:m], r, settings.observe, inflation=settings.inflation,
                            method=settings.analysis)
        x_mean, theta_mean = ensemble_mean(post)                              # (12,), (P,)
        return post, nis, x_mean, theta_mean

    return update


def estimating_cycle(inner: Callable, vehicle: Vehicle, settings: EstimationSettings,
                     control_period: float, max_dt: float, integrator: str,
                     members: int) -> Callable:
    """``cycle(state: EstimatingState, qpos, qvel, goal, key)`` around the controller's
    ``inner(state, qpos, qvel, goal, key, phys)`` (module docstring)."""
    params = settings.params
    update = filter_update(vehicle, settings, control_period, max_dt, integrator, members)
    qa, va = vehicle.qpos_adr, vehicle.qvel_adr
    qpos0 = np.asarray(vehicle.model.qpos0)
    nv = vehicle.model.nv

    def cycle(state: EstimatingState, qpos, qvel, goal, key):
        y = free_joint_to_state(qpos[qa:qa + 7], qvel[va:va + 6])           # (12,)
        post, nis, x_mean, theta_mean = update(state, y, key)
        q7, v6 = state_to_free_joint(x_mean)
        plan_qpos = jnp.asarray(qpos0, qpos.dtype).at[qa:qa + 7].set(q7)
        plan_qvel = jnp.zeros(nv, qvel.dtype).at[va:va + 6].set(v6)
        # plan with the parameters' posterior mean, or member e of the controls with member e
        # of the filter (``plan_with``)
        theta = theta_mean[None] if settings.plan_with == "mean" else post.theta
        ctrl, control, info = inner(state.control, plan_qpos, plan_qvel, goal, key,
                                    physical(params, theta))
        _, theta_std = parameter_stats(post)
        estimate = Estimate(x_mean, theta_mean, theta_std, nis)
        new_state = EstimatingState(control, post.members, post.theta,
                                    jnp.ones((), state.started.dtype),
                                    jnp.asarray(ctrl, state.applied.dtype))
        return ctrl, new_state, info._replace(estimate=estimate)

    return cycle


def host_filter(vehicle: Vehicle, settings: EstimationSettings, control_period: float,
                max_dt: float, integrator: str, members: int) -> Callable:
    """The filter alone, one jitted call a cycle, for a controller that plans on the host
    (NMPC): ``call(state: EstimatingState, y (12,), key, index) -> (state, Estimate)``, the
    returned state's ``applied`` left for the caller to set once it has its command; before
    the first cycle the prior is drawn first (``first_prior``), in a second small program."""
    update = filter_update(vehicle, settings, control_period, max_dt, integrator, members)
    draw = first_prior(settings, members)

    @jax.jit
    def analysed(state, y, key, index):
        post, nis, x_mean, theta_mean = update(state, y, jax.random.fold_in(key, index))
        _, theta_std = parameter_stats(post)
        return (EstimatingState(state.control, post.members, post.theta,
                                jnp.ones((), state.started.dtype), state.applied),
                Estimate(x_mean, theta_mean, theta_std, nis))

    def call(state, y, key, index):
        return analysed(draw(state, y, key, index), y, key, index)

    call.programs = (draw.program, analysed)      # jitted, one compilation each
    return call
