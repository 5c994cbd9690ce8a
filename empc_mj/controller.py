"""The receding-horizon EMPC controller (the paper's "Ensemble Model Predictive Control"): each
cycle samples a first-guess control ensemble around the last command, forecasts every member
over the horizon, updates the ensemble toward the goal with the ensemble Kalman analysis, and
applies a command selected from the posterior ensemble.

evosax-style: hyper-parameters (``EMPCParams``) are static and separate from the evolving state
pytree; PRNG keys come in explicitly each cycle and are never stored. The interface, the compile
cache and the call are the controllers' common scaffold (``controller_base``, ``cycle_call``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from .controller_base import (ControllerParams, ControllerState, SamplingController, boolean,
                              cycle_info, next_state, one_of, option, positive_int,
                              positive_number)
from .cycle_call import MAX_CYCLE_INDEX, CycleInfo
from .errors import UserError
from .estimation_settings import model_actuators
from .model import CONTROLLED
from .sampling import (SELECTIONS, actuator_basis, kept_std, min_time_member, sample_knots,
                       sample_prior, select, shifted_plan)
from .state import ANGLE_MASK
from .update import (empc_update, finite_members, relinearised_outcomes,
                     trajectory_product_update, trajectory_update)

__all__ = ["EMPC", "EMPCParams", "CycleInfo", "MAX_CYCLE_INDEX"]

UPDATE_METHODS = ("svd", "gram")


def _rtol(v):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v < 1:
        return "must be in [0, 1)"
    return None


@dataclass(frozen=True)
class EMPCParams(ControllerParams):
    """EMPC's options, settable from ``controller_options`` as every controller's; a config's
    top-level keys of the same names (``selection``, ``perturb_goals``, ``svd_rtol``,
    ``update_method``, ``perturbation_basis``, ``posterior_bounds``) are their defaults, so that
    existing configs run as before."""

    selection: str = option("median", one_of(*SELECTIONS),
                            "the command from U+: the median (the paper's, robust to "
                            "outliers), the mean, or min_time (the member whose forecast "
                            "reaches the goal first; the median while none does)")
    reach_mae: float = option(0.01, positive_number,
                              "min_time: the goal tolerance, a 12-variable MAE")
    trajectory_form: str = option("stack", one_of("stack", "product"),
                                  "objective trajectory: the stacked update, or the paper's "
                                  "product of per-period updates taken in order")
    perturb_goals: bool = option(False, boolean, "perturbed goals z_e ~ N(z, C_zz)")
    svd_rtol: float = option(0.0, _rtol, "truncate singular values below rtol * max")
    update_method: str = option("svd", one_of(*UPDATE_METHODS),
                                "the paper's square-root form (svd) or the same gain from the "
                                "small Gram matrix (gram, faster on a GPU)")
    rho_basis: str = option("variables", one_of("variables", "authors"),
                            "rho weights the performance variables (the paper), or the SVD's "
                            "directions of spread in order (the authors' code; svd, terminal)")

    sampling: str = option("random", one_of("random", "exact"),
                           "the first guess's draws: random, or moved to exact sample moments "
                           "(mean 0, covariance I over the perturbed directions; "
                           "sampling.exact_moments), which takes the draw's chance out of the "
                           "gain; needs more members than directions")
    iterations: int = option(1, positive_int,
                             "Gauss-Newton steps of the performance index a cycle: each after "
                             "the first forecasts the prior's members moved to the last "
                             "posterior mean and updates the prior with what it shows "
                             "(update.relinearised_outcomes); 1 is the paper's update")
    perturbation_basis: str = option(
        "wrench", one_of("wrench", "actuators"),
        "the first guess's directions: the four of the wrench (thrust, roll, pitch, yaw torque; "
        "the paper's), or every actuator: the allocation's null space added at the same scale "
        "(sampling.actuator_basis), so that the update can trade one rotor against another on "
        "a vehicle with more than four")
    posterior_bounds: str = option(
        "clip", one_of("clip", "project"),
        "the posterior in the actuators' range: each member clipped (the paper's), or first the "
        "ensemble moved to the most probable command in the range (bounds.box_projection), so "
        "that a rotor held at its bound is made up by the others")

    # From the config's top level only (the closed loop builds the goals to match them):
    objective: str = "terminal"          # "terminal" or "trajectory" (every period's goal)
    indicators: tuple = ()               # o_n per period, () every period
    knots: int = 1                       # piecewise-constant commands over the horizon

    @classmethod
    def config_defaults(cls, config) -> dict:
        return {name: getattr(config, name) for name in cls.options() if hasattr(config, name)}

    @classmethod
    def from_config(cls, config) -> "EMPCParams":
        params = super().from_config(config)
        if params.selection == "min_time" and (config.trajectory is not None
                                               or config.objective != "terminal"):
            raise UserError("invalid configuration: selection min_time needs a goal to reach: "
                            "a terminal objective without a trajectory")
        if params.rho_basis == "authors" and (params.update_method != "svd"
                                              or config.objective != "terminal"):
            raise UserError("invalid configuration: rho_basis authors pairs rho with the "
                            "terminal update's singular directions: it needs update_method svd "
                            "and the terminal objective")
        product = config.objective == "trajectory" and params.trajectory_form == "product"
        if params.posterior_bounds == "project" and (params.rho_basis != "variables" or product):
            raise UserError("invalid configuration: posterior_bounds project needs the posterior "
                            "of one update: rho_basis variables, and the stacked trajectory form")
        per_knot = (model_actuators(config.model) if params.perturbation_basis == "actuators"
                    else len(CONTROLLED))
        directions = config.control_knots * per_knot             # the draws' dimension
        if params.sampling == "exact" and config.ensemble <= directions:
            raise UserError(f"invalid configuration: controller_options empc.sampling exact "
                            f"needs more members than perturbed directions "
                            f"({config.control_knots} knots x {per_knot} = {directions}), "
                            f"got ensemble {config.ensemble}")
        return dataclasses.replace(params, objective=config.objective,
                                   indicators=tuple(config.objective_indicators),
                                   knots=config.control_knots)


class EMPC(SamplingController):
    """EMPC for one vehicle, horizon and ensemble; the compiled cycle is shared per
    configuration."""

    name = "empc"
    params_type = EMPCParams

    def build_cycle(self, sh):
        p = self.params
        mask = jnp.asarray(ANGLE_MASK)
        if p.perturbation_basis == "actuators":     # the first guess along every actuator
            P = actuator_basis(self.vehicle.perturbation, self.vehicle.allocation[CONTROLLED])
            sh = dataclasses.replace(sh, P=jnp.asarray(P, sh.P.dtype),
                                     P_pinv=jnp.asarray(np.linalg.pinv(P), sh.P.dtype))
        if p.knots > 1:
            return self._knotted_cycle(sh, mask)

        def cycle(state: ControllerState, qpos, qvel, goal, key, phys=None):
            k_prior, k_goal = jax.random.split(key)
            # sample: the first guess around the last command, in the vehicle's wrench basis
            U = sample_prior(k_prior, state.center, state.sigma, sh.P, p.ensemble, sh.lo,
                             sh.hi, exact=p.sampling == "exact")              # (E, nu)
            options = dict(angle_mask=mask, key=k_goal, perturb_goals=p.perturb_goals,
                           svd_rtol=p.svd_rtol, ctrl_lo=sh.lo, ctrl_hi=sh.hi,
                           method=p.update_method, rho_basis=p.rho_basis,
                           bounds=p.posterior_bounds)
            # forecast: every member's command held over the horizon; the whole forecast where
            # the objective or the selection reads every period
            whole = p.objective == "trajectory" or p.selection == "min_time"
            Z_all = sh.forecast(qpos, qvel, U, phys) if whole else None       # (E, N, 12)
            Z_hat = Z_all[:, -1, :] if whole else sh.forecast(qpos, qvel, U, phys)[:, -1, :]
            Z_raw, keep = Z_hat, None                                         # (E, 12)
            if p.drop_non_finite:
                U, Z_hat, Z_all, keep = self._left_out(U, Z_hat, Z_all)
            # update: the ensemble Kalman analysis toward the goal (every period's, or the last)
            goal = jnp.asarray(goal, U.dtype)
            every_period = p.objective == "trajectory"

            def update(Z):          # Z: (E, N, 12) for every period's goal, else (E, 12)
                if every_period:
                    return self._trajectory_update(U, Z, goal.reshape(Z.shape[1:]), sh.rho,
                                                   options)
                return empc_update(U, Z, goal, sh.rho, **options)

            U_post = update(Z_all if every_period else Z_hat)
            for _ in range(p.iterations - 1):   # relinearised about the posterior mean
                moved = jnp.clip(U + (U_post.mean(axis=0) - U.mean(axis=0)), sh.lo, sh.hi)
                M_all = sh.forecast(qpos, qvel, moved, phys) if whole else None
                M_hat = M_all[:, -1, :] if whole else sh.forecast(qpos, qvel, moved, phys)[:, -1]
                if p.drop_non_finite:
                    moved, M_hat, M_all, _ = self._left_out(moved, M_hat, M_all)
                U_post = update(relinearised_outcomes(U, moved, M_all if every_period else M_hat,
                                                      mask))
            # select: the plant's command from the posterior ensemble
            if p.selection == "min_time":
                ctrl = self._min_time(U, U_post, Z_all, goal, mask)          # (nu,)
            else:
                ctrl = select(U_post, p.selection, keep)                      # (nu,)
            post_std = kept_std(U_post, keep)                                 # (nu,)
            info = cycle_info(post_std, state.sigma, Z_raw, Z_hat, sh.rho, tracks=Z_all,
                              count_dropped=p.drop_non_finite)
            return ctrl, next_state(p.spread, state, ctrl, post_std, sh.P), info

        return cycle

    def _trajectory_update(self, U, Z_all, goals, rho, options):
        """The trajectory objective's update in the chosen form (``trajectory_form``)."""
        update = (trajectory_product_update if self.params.trajectory_form == "product"
                  else trajectory_update)
        return update(U, Z_all, goals, rho, self.params.indicators or None, **options)

    @staticmethod
    def _left_out(U, Z_hat, Z_all):
        """The second program's (``SamplingController.step``): members whose forecast is not
        finite replaced by the kept members' mean (``update.finite_members``), over the whole
        forecast where the cycle keeps it; (U, Z_hat, Z_all, keep (E,))."""
        if Z_all is None:
            U, Z_hat, keep = finite_members(U, Z_hat)
            return U, Z_hat, None, keep
        U, flat, keep = finite_members(U, Z_all.reshape(Z_all.shape[0], -1))
        Z_all = flat.reshape(Z_all.shape)
        return U, Z_all[:, -1, :], Z_all, keep

    def _min_time(self, U, U_post, Z_all, goal, mask):
        """The min_time member's controls (m,), the median while no member reaches the goal."""
        best = min_time_member(U, U_post, Z_all, goal, self.params.reach_mae, mask)
        return jnp.where(best >= 0, U_post[jnp.maximum(best, 0)], select(U_post, "median"))

    def _knotted_cycle(self, sh, mask):
        """The cycle with K piecewise-constant commands over the horizon (``control_knots``):
        the update moves the flattened knots (E, K nu) together; the plant gets the selected
        plan's first knot; the next first guess is centred on that plan shifted by one period
        (``sampling.shifted_plan``), as MuJoCo MPC and hydrax warm-start their splines."""
        p, K = self.params, self.params.knots
        segment = self.spec.periods // K
        lo, hi = jnp.tile(sh.lo, K), jnp.tile(sh.hi, K)                      # (K nu,)

        def cycle(state: ControllerState, qpos, qvel, goal, key, phys=None):
            k_prior, k_goal = jax.random.split(key)
            U = sample_knots(k_prior, state.center, state.sigma, sh.P, p.ensemble, sh.lo,
                             sh.hi, exact=p.sampling == "exact")              # (E, K, nu)
            E, nu = U.shape[0], U.shape[2]
            Z_all = sh.forecast(qpos, qvel, U, phys)                          # (E, N, 12)
            goal = jnp.asarray(goal, U.dtype)
            options = dict(angle_mask=mask, key=k_goal, perturb_goals=p.perturb_goals,
                           svd_rtol=p.svd_rtol, ctrl_lo=lo, ctrl_hi=hi, method=p.update_method,
                           rho_basis=p.rho_basis, bounds=p.posterior_bounds)
            flat = U.reshape(E, K * nu)                                       # (E, K nu)
            Z_raw, keep = Z_all[:, -1], None
            if p.drop_non_finite:
                flat, _, Z_all, keep = self._left_out(flat, Z_raw, Z_all)

            def update(Z_all):
                if p.objective == "trajectory":
                    return self._trajectory_update(flat, Z_all, goal.reshape(Z_all.shape[1:]),
                                                   sh.rho, options)
                return empc_update(flat, Z_all[:, -1], goal, sh.rho, **options)

            post = update(Z_all)
            for _ in range(p.iterations - 1):   # relinearised about the posterior mean
                moved = jnp.clip(flat + (post.mean(axis=0) - flat.mean(axis=0)), lo, hi)
                M_all = sh.forecast(qpos, qvel, moved.reshape(E, K, nu), phys)
                if p.drop_non_finite:
                    moved, _, M_all, _ = self._left_out(moved, M_all[:, -1], M_all)
                post = update(relinearised_outcomes(flat, moved, M_all, mask))
            U_post = post.reshape(E, K, nu)
            if p.selection == "min_time":
                plan = self._min_time(flat, post, Z_all, goal, mask).reshape(K, nu)
            else:
                plan = select(U_post, p.selection, keep)                      # (K, nu)
            post_std = kept_std(U_post[:, 0], keep)                           # (nu,)
            Z_hat = Z_all[:, -1]                                              # (E, 12)
            info = cycle_info(post_std, state.sigma, Z_raw, Z_hat, sh.rho, tracks=Z_all,
                              count_dropped=p.drop_non_finite)
            sigma = p.spread.next_sigma(state.sigma, post_std, sh.P)
            return plan[0], ControllerState(shifted_plan(plan, segment), sigma), info

        return cycle
