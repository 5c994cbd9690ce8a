"""What every sampling-based baseline shares with EMPC, so that only the update rule differs.

* The forecast: ``forecast.make_forecast`` with the run's ``ForecastSpec`` (same MJX model, grid
  and horizon); each member's command is held over the horizon, as in the paper.
* The first guess: ``sampling.sample_prior`` with the vehicle's perturbation basis P and the
  spread rule's sigma, centred on the previously applied command (the trim on the first cycle).
* The objective: EMPC's own performance index (``update.empc_update``'s docstring),

      J(u) = 1/2 ||z - z_hat_N(u)||^2_{C_zz^-1} + 1/2 ||u - u_bar||^2_{C_uu^-1},

  with C_zz = diag(rho^2) (angle errors wrapped to (-pi, pi]), u_bar the prior mean (the centre)
  and C_uu = sigma^2 P P^T the prior covariance. P is (nu, 4): for more than four actuators
  C_uu is rank-deficient and its pseudo-inverse is used,
  (u - u_bar)^T C_uu^+ (u - u_bar) = ||P^+ (u - u_bar)||^2 / sigma^2, which for an unclipped
  sample u = u_bar + sigma P eps is exactly ||eps||^2 (``objective``).
* The interface: ``init() -> state``, ``step(state, qpos, qvel, goal, key) -> (ctrl, state,
  CycleInfo)``; the whole cycle is one jit call, compiled once per configuration and shared
  through ``_CACHE``; PRNG keys come in per cycle.

A baseline's hyper-parameters come from ``RunConfig.controller_options`` and are checked by
``parse_options`` against the module's ``OPTIONS`` table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..controller import CycleInfo, jit_cycle
from ..errors import UserError
from ..forecast import ForecastSpec, make_forecast
from ..model import Vehicle
from ..runtime import jit_key
from ..sampling import SpreadRule, sample_prior
from ..state import ANGLE_MASK, POS, wrap_error
from ..update import whitened_gram

_CACHE: dict = {}
TRACE_COUNT: dict = {}   # controller name -> times its cycle was traced (tests: no recompile)


class BaselineState(NamedTuple):
    center: jax.Array   # (nu,) mean of the next first-guess ensemble (the applied command)
    sigma: jax.Array    # () prior spread, in units of the vehicle's perturbation basis


# --- options ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class Option:
    default: object
    check: Callable      # value -> error text, or None when the value is fine
    doc: str


def positive_number(v):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        return "must be a positive number"
    return None


def optional_positive_number(v):
    return None if v is None else positive_number(v)


def fraction(v):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v <= 1:
        return "must be a number in (0, 1]"
    return None


def positive_int(v):
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        return "must be an integer >= 1"
    return None


def boolean(v):
    return None if isinstance(v, bool) else "must be true or false"


def noise_scale_option() -> Option:
    return Option(1.0, positive_number, "sampling spread as a multiple of the prior sigma "
                  "(1: EMPC's first guess); the objective's C_uu keeps the prior sigma")


def parse_options(controller: str, given: dict, table: dict[str, Option]) -> dict:
    """``given`` (the config's controller_options) merged over the defaults of ``table``;
    unknown keys and bad values raise a one-line ``UserError``."""
    given = dict(given or {})
    unknown = sorted(set(given) - set(table))
    if unknown:
        known = ", ".join(table) or "none"
        raise UserError(f"invalid configuration: unknown controller_options for {controller}: "
                        f"{', '.join(unknown)} (known: {known})")
    out = {}
    for name, opt in table.items():
        value = given.get(name, opt.default)
        if (isinstance(value, int) and not isinstance(value, bool)
                and isinstance(opt.default, float)):
            value = float(value)
        why = opt.check(value)
        if why:
            raise UserError(f"invalid configuration: controller_options {controller}.{name} "
                            f"{why}, got {value!r}")
        out[name] = value
    return out


# --- the shared pieces of a cycle --------------------------------------------------------------

def objective(U, Z_hat, goal, rho, center, sigma, P_pinv, angle_mask=ANGLE_MASK):
    """EMPC's performance index per member, J (E,) (see the module docstring).

    U (E, nu) commands, Z_hat (E, 12) terminal forecasts, goal (12,), rho (12,), center (nu,)
    the prior mean, sigma () the prior spread, P_pinv (k, nu) the pseudo-inverse of the basis.
    A member whose forecast or cost is not finite gets J = +inf (never selected, zero weight).
    """
    D = wrap_error(Z_hat - goal, jnp.asarray(angle_mask)) / rho          # (E, 12) whitened
    eps = (U - center) @ P_pinv.T / sigma                                 # (E, k)
    J = 0.5 * jnp.sum(D * D, axis=1) + 0.5 * jnp.sum(eps * eps, axis=1)
    return jnp.where(jnp.isfinite(J), J, jnp.inf)


@dataclass(frozen=True)
class SamplerParams:
    """Hyper-parameters every sampling baseline shares (static under jit); each algorithm's
    own follow in its subclass."""

    ensemble: int = 100                      # E, rollouts per cycle
    rho: tuple[float, ...] = (1e-3,) * 12    # EMPC's tolerances, the objective's weights
    spread: SpreadRule = SpreadRule()        # EMPC's prior spread rule
    noise_scale: float = 1.0                 # sampling spread in units of EMPC's prior sigma


def sample_ensemble(key, center, sigma, P, E, lo, hi, nominal: bool, noise_scale: float = 1.0):
    """The first guess (``sampling.sample_prior`` at ``noise_scale`` times the prior sigma; 1 is
    EMPC's own draw); with ``nominal`` member 0 is the centre itself (predictive sampling's
    unperturbed candidate)."""
    U = sample_prior(key, center, noise_scale * sigma, P, E, lo, hi)
    if nominal:
        U = U.at[0].set(jnp.clip(center, lo, hi))
    return U


@dataclass(frozen=True)
class Shared:
    """The constants a cycle closes over (built once per compiled configuration)."""

    forecast: Callable
    lo: jax.Array
    hi: jax.Array
    P: jax.Array          # (nu, k)
    P_pinv: jax.Array     # (k, nu)
    rho: jax.Array        # (12,)


class SamplingController:
    """Base of the baselines: the EMPC interface around a subclass's ``build_cycle(shared)``,
    which returns ``cycle(state, qpos, qvel, goal, key) -> (ctrl, new_state, CycleInfo)``."""

    name = "baseline"

    def __init__(self, vehicle: Vehicle, spec: ForecastSpec, params):
        self.vehicle, self.spec, self.params = vehicle, spec, params
        key = (type(self).__name__, vehicle.path, vehicle.sha256, spec, params, jit_key())
        if key not in _CACHE:
            _CACHE[key] = jit_cycle(self._traced(self.build_cycle(self._shared())), vehicle)
        self._cycle = _CACHE[key]

    @property
    def rollouts_per_cycle(self) -> int:
        """Forecast rollouts per control cycle, each ``spec.periods`` periods long."""
        return self.params.ensemble

    def _traced(self, cycle):
        name = self.name

        def counted(*args):
            TRACE_COUNT[name] = TRACE_COUNT.get(name, 0) + 1
            return cycle(*args)
        return counted

    def _shared(self) -> Shared:
        v, dtype = self.vehicle, jnp.result_type(float)
        P = np.asarray(v.perturbation, float)
        return Shared(forecast=make_forecast(v, self.spec),
                      lo=jnp.asarray(v.ctrl_lo, dtype), hi=jnp.asarray(v.ctrl_hi, dtype),
                      P=jnp.asarray(P, dtype), P_pinv=jnp.asarray(np.linalg.pinv(P), dtype),
                      rho=jnp.asarray(self.params.rho, dtype))

    def build_cycle(self, sh: Shared):   # pragma: no cover - abstract
        raise NotImplementedError

    def init(self) -> BaselineState:
        dtype = jnp.result_type(float)     # host arrays, as controller.EMPC.init
        return BaselineState(center=np.asarray(self.vehicle.trim, dtype),
                             sigma=np.asarray(self.params.spread.sigma0, dtype))

    def step(self, state: BaselineState, qpos, qvel, goal, key, index: int = 0):
        """One control cycle from the plant's qpos/qvel with ``fold_in(key, index)``; returns
        (ctrl (nu,) NumPy, state, info) (``controller.jit_cycle``)."""
        return self._cycle(state, qpos, qvel, goal, key, index)


def next_state(spread: SpreadRule, state: BaselineState, ctrl, post_std, P) -> BaselineState:
    """Centre the next first guess on the applied command; the spread rule sets its sigma."""
    return BaselineState(center=ctrl, sigma=spread.next_sigma(state.sigma, post_std, P))


def cycle_info(post_std, sigma, Z_hat, Z_prior, rho) -> CycleInfo:
    """``CycleInfo`` for a baseline: forecast positions/mean over the rollouts ``Z_hat`` (E, 12),
    the gain-health Gram matrix from the prior-drawn ensemble ``Z_prior`` (``weakest_singular``
    solves it on the host when read)."""
    return CycleInfo(posterior_std=post_std, prior_sigma=sigma, forecast_pos=Z_hat[:, POS],
                     forecast_mean=Z_hat.mean(axis=0),
                     spread_gram=whitened_gram(Z_prior, rho, jnp.asarray(ANGLE_MASK)))


def spread_from_config(config) -> SpreadRule:
    return SpreadRule(config.spread, config.sigma0, config.spread_floor)


def single_pass_cycle(params, sh, choose, nominal: bool):
    """The cycle of a one-shot sampler (MPPI, predictive sampling): draw the first guess once,
    forecast it, score every member with J, and let ``choose(U, J) -> (ctrl, post_std)`` pick
    the command; only ``choose`` differs between the algorithms."""

    def cycle(state, qpos, qvel, goal, key):
        U = sample_ensemble(key, state.center, state.sigma, sh.P, params.ensemble, sh.lo, sh.hi,
                            nominal, params.noise_scale)
        Z_hat = sh.forecast(qpos, qvel, U)[:, -1, :]                       # (E, 12)
        goal = jnp.asarray(goal, U.dtype)
        J = objective(U, Z_hat, goal, sh.rho, state.center, state.sigma, sh.P_pinv)
        ctrl, post_std = choose(U, J)
        info = cycle_info(post_std, state.sigma, Z_hat, Z_hat, sh.rho)
        return ctrl, next_state(params.spread, state, ctrl, post_std, sh.P), info

    return cycle
