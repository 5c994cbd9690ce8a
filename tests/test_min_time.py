"""The min_time selection (empc_mj.sampling.min_time_member): the earliest member to reach the
goal, its forecasts from the ensemble's linear model, and its configuration."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from empc_mj.controllers import controller_params
from empc_mj.errors import UserError
from empc_mj.sampling import min_time_member
from empc_mj.scenarios import default_config
from empc_mj.state import ANGLE_MASK

E, NU, N = 30, 4, 4


def linear_ensemble(rng):
    """z_n = G_n u + c (exactly linear, so the ensemble's regression is exact)."""
    G = rng.normal(size=(N, 12, NU))
    U = rng.normal(size=(E, NU))
    Z = np.einsum("noj,ej->eno", G, U)
    return G, U, Z


def test_the_earliest_member_to_reach_is_chosen(rng):
    G, U, Z = linear_ensemble(rng)
    U_post = U + 0.1 * rng.normal(size=U.shape)
    Z_post = np.einsum("noj,ej->eno", G, U_post)          # the posterior's true forecasts
    goal = Z_post[7, 2].copy()                              # member 7 is on the goal at period 3
    Z_post_mae = np.mean(np.abs(goal - Z_post), axis=-1)    # (E, N)
    tol = 0.5 * np.sort(Z_post_mae[:, :2].ravel())[0]       # nobody within it before period 3
    assert tol > 0 and Z_post_mae[7, 2] == 0
    with jax.enable_x64(True):
        best = min_time_member(*(jnp.asarray(a) for a in (U, U_post, Z, goal)), tol,
                               jnp.zeros(12, bool))
    reached_at_3 = np.flatnonzero(Z_post_mae[:, 2] < tol)
    # among those that reach at period 3 (member 7 at least), the closest at the horizon
    assert int(best) == reached_at_3[np.argmin(Z_post_mae[reached_at_3, -1])]
    with jax.enable_x64(True):    # a tolerance none meets: -1, and the caller takes the median
        none = min_time_member(*(jnp.asarray(a) for a in (U, U_post, Z, goal + 100.0)), tol,
                               jnp.asarray(ANGLE_MASK))
    assert int(none) == -1


def test_min_time_is_refused_where_there_is_no_goal_to_reach():
    cfg = default_config("figure8").replace(selection="min_time")
    with pytest.raises(UserError, match="min_time needs a goal to reach"):
        controller_params(cfg)
    climb = default_config("climb").replace(selection="min_time",
                                            controller_options={"reach_mae": 0.003})
    assert controller_params(climb).reach_mae == 0.003
    with pytest.raises(UserError, match="reach_mae must be a positive number"):
        controller_params(climb.replace(controller_options={"reach_mae": -1}))
