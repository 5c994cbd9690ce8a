"""One scaffold for every controller on the shared forecast engine (EMPC and the baselines), as
hydrax's ``SamplingBasedController`` is for its algorithms: a subclass gives its params class
and ``build_cycle``; the base gives the interface, the constants a cycle closes over and one
cache of compiled cycles.

* The interface: ``init() -> state``, ``step(state, qpos, qvel, goal, key, index=0) -> (ctrl,
  state, CycleInfo)``; the whole cycle is one jit call (``cycle_call.jit_cycle``), compiled once
  per configuration and run settings (``runtime.RuntimeOptions``); PRNG keys come in per cycle.
* The state: the centre of the next first guess (the applied command; the trim on the first
  cycle) and the prior's spread, which the spread rule sets (``sampling.SpreadRule``).
* The params: the shared ensemble size, tolerances and spread rule from the run's config, then
  the algorithm's own options, declared as fields with ``option`` (default and check) and set
  from ``RunConfig.controller_options`` (``ControllerParams.from_config``).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .cycle_call import CycleInfo, jit_cycle
from .errors import UserError
from .estimating import estimating_cycle, first_prior, initial_state, measured_state
from .estimation_settings import EstimationSettings
from .forecast import ForecastSpec, make_forecast
from .model import Vehicle
from .runtime import DEFAULT_OPTIONS, RuntimeOptions
from .sampling import SpreadRule
from .state import ANGLE_MASK, POS
from .update import kept_mean_filled, whitened_gram


class ControllerState(NamedTuple):
    center: jax.Array   # (nu,) mean of the next first-guess ensemble (the applied command);
    # (K, nu) with control knots (the last plan, shifted by a period)
    sigma: jax.Array    # () prior spread, in units of the vehicle's perturbation basis
    # (NumPy between cycles: jit_cycle carries the state through the host with the command)


# --- options: a params field with a default and a check ---------------------------------------

def option(default, check: Callable, doc: str):
    """A params field settable from ``controller_options``; ``check(value)`` returns the error
    text, or None when the value is fine."""
    return dataclasses.field(default=default, metadata={"check": check, "doc": doc})


def positive_number(v):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        return "must be a positive number"
    return None


def positive_numbers(v):
    """A positive number, or a non-empty list of them (``noise_scale``'s groups of members)."""
    if isinstance(v, (list, tuple)):
        if not v or any(positive_number(x) for x in v):
            return "must be a positive number or a non-empty list of positive numbers"
        return None
    return positive_number(v)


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


def one_of(*choices: str) -> Callable:
    return lambda v: None if v in choices else f"must be one of {', '.join(choices)}"


@dataclass(frozen=True)
class ControllerParams:
    """What every controller shares (static under jit); each algorithm's options follow in its
    subclass, as ``option`` fields."""

    ensemble: int = 100                      # E, rollouts per cycle
    rho: tuple[float, ...] = (1e-3,) * 12    # per-variable tolerance, C_zz = diag(rho^2)
    spread: SpreadRule = SpreadRule()        # the prior's spread rule
    # the second program's: leave out and count members whose forecast is not finite (``step``)
    drop_non_finite: bool = False

    @classmethod
    def options(cls) -> dict[str, dataclasses.Field]:
        return {f.name: f for f in dataclasses.fields(cls) if "check" in f.metadata}

    @classmethod
    def config_defaults(cls, config) -> dict:
        """Option values taken from other config keys when ``controller_options`` omits them."""
        return {}

    @classmethod
    def from_config(cls, config) -> "ControllerParams":
        """The params of ``config``: its shared keys, then ``controller_options`` over the
        options' defaults; an unknown key or a bad value is one ``UserError`` line."""
        name, given = config.controller, dict(config.controller_options or {})
        table = cls.options()
        unknown = sorted(set(given) - set(table))
        if unknown:
            raise UserError(f"invalid configuration: unknown controller_options for {name}: "
                            f"{', '.join(unknown)} (known: {', '.join(table) or 'none'})")
        defaults = cls.config_defaults(config)
        values = {}
        for key, f in table.items():
            value = given[key] if key in given else defaults.get(key, f.default)
            if (isinstance(value, int) and not isinstance(value, bool)
                    and isinstance(f.default, float)):
                value = float(value)
            if isinstance(value, list):       # JSON lists: hashable, as a compile-cache key
                value = tuple(value)
            why = f.metadata["check"](value)
            if why:
                where = f"controller_options {name}.{key}" if key in given else key
                raise UserError(f"invalid configuration: {where} {why}, got {value!r}")
            values[key] = value
        spread = SpreadRule(config.spread, config.sigma0, config.spread_floor)
        return cls(ensemble=config.ensemble, rho=tuple(config.rho), spread=spread,
                   **values).checked(name)

    def checked(self, name: str) -> "ControllerParams":
        """Checks across fields (one ``UserError`` line); returns the params."""
        return self


@dataclass(frozen=True)
class Shared:
    """The constants a cycle closes over (built once per compiled configuration)."""

    forecast: Callable
    lo: jax.Array
    hi: jax.Array
    P: jax.Array          # (nu, k)
    P_pinv: jax.Array     # (k, nu)
    rho: jax.Array        # (12,)


_CACHE: dict = {}   # (controller, vehicle, spec, params, run settings) -> the compiled call
_FIRST_PRIOR: dict = {}   # (vehicle, estimation, filter members) -> (measured_state, draw)


class SamplingController:
    """Base of every controller: the interface around a subclass's ``build_cycle(shared)``,
    which returns ``cycle(state, qpos, qvel, goal, key, phys=None) -> (ctrl, new_state,
    CycleInfo)``; with ``estimation`` (an ``EstimationSettings`` that is on) the ensemble
    filter runs first in the same call and the cycle plans from its posterior
    (``estimating``)."""

    name = "base"
    params_type = ControllerParams

    def __init__(self, vehicle: Vehicle, spec: ForecastSpec, params,
                 options: RuntimeOptions = DEFAULT_OPTIONS,
                 estimation: EstimationSettings | None = None):
        self.vehicle, self.spec, self.params, self.options = vehicle, spec, params, options
        self.estimation = estimation if estimation is not None and estimation.on else None
        self._cycle = self._compiled()
        self._robust = None     # compiled on the first cycle whose forecast is not finite

    def _compiled(self):
        """The compiled call of this controller, shared per configuration."""
        key = (type(self), self.vehicle.path, self.vehicle.sha256, self.spec, self.params,
               self.options.cache_key(), self.estimation)
        if key not in _CACHE:
            cycle = self.build_cycle(self._shared())
            if self.estimation is not None:     # the filter's analysis, then this cycle
                cycle = estimating_cycle(cycle, self.vehicle, self.estimation,
                                         self.spec.control_period, self.spec.max_dt,
                                         self.spec.integrator, self.filter_members)
            _CACHE[key] = jit_cycle(cycle, self.vehicle, self.options)
        return _CACHE[key]

    @property
    def filter_members(self) -> int:
        """The estimator's ensemble size (the controller's E unless set)."""
        return self.estimation.members(self.params.ensemble) if self.estimation else 0

    @property
    def rollouts_per_cycle(self) -> int:
        """Forecast rollouts per control cycle, each ``spec.periods`` periods long."""
        return self.params.ensemble

    def _shared(self) -> Shared:
        v, dtype = self.vehicle, jnp.result_type(float)
        P = np.asarray(v.perturbation, float)
        return Shared(forecast=make_forecast(v, self.spec, parametric=bool(self.estimation)),
                      lo=jnp.asarray(v.ctrl_lo, dtype), hi=jnp.asarray(v.ctrl_hi, dtype),
                      P=jnp.asarray(P, dtype), P_pinv=jnp.asarray(np.linalg.pinv(P), dtype),
                      rho=jnp.asarray(self.params.rho, dtype))

    def build_cycle(self, sh: Shared):   # pragma: no cover - abstract
        """``cycle(state, qpos, qvel, goal, key, phys=None)``: ``phys`` (E', 11), the
        estimator's parameter members, goes to ``sh.forecast`` as it is."""
        raise NotImplementedError

    def initial_center(self):
        """The first cycle's first-guess centre: the hover trim (nu,), on every knot (K, nu)
        for a controller with control knots (``params.knots``)."""
        knots = getattr(self.params, "knots", 1)
        trim = self.vehicle.trim
        return trim if knots == 1 else np.tile(trim, (knots, 1))

    def init(self):
        """The state before the first cycle: a ``ControllerState``, inside an
        ``estimating.EstimatingState`` for an estimating controller."""
        dtype = jnp.result_type(float)     # host arrays: the state travels in the call's vector
        state = ControllerState(center=np.asarray(self.initial_center(), dtype),
                                sigma=np.asarray(self.params.spread.sigma0, dtype))
        if self.estimation is None:
            return state
        return initial_state(state, self.estimation, self.filter_members)

    def _first_prior(self, state, qpos, qvel, key, index):
        """The filter's prior drawn around the first measurement, ahead of the first cycle
        (``estimating.first_prior``); a started state passes through."""
        if np.asarray(state.started) > 0:
            return state
        k = (self.vehicle.path, self.vehicle.sha256, self.estimation, self.filter_members)
        if k not in _FIRST_PRIOR:
            _FIRST_PRIOR[k] = (measured_state(self.vehicle),
                               first_prior(self.estimation, self.filter_members))
        measured, draw = _FIRST_PRIOR[k]
        return draw(state, measured(qpos, qvel), key, index)

    def step(self, state: ControllerState, qpos, qvel, goal, key, index: int = 0):
        """One control cycle from the plant's qpos/qvel with ``fold_in(key, index)``; returns
        (ctrl (nu,) NumPy, state, info) (``cycle_call.jit_cycle``).

        A cycle whose command or forecast mean is not finite (some member's forecast blew up)
        runs again, same inputs and key, in a second program that leaves such members out of
        the update and counts them (``info.dropped_members``). The everyday program never
        looks, so it stays the one compiled before, bit for bit.
        """
        if self.estimation is not None:   # the filter's first prior, drawn on the host
            state = self._first_prior(state, qpos, qvel, key, index)
        ctrl, new_state, info = self._cycle(state, qpos, qvel, goal, key, index)
        if np.isfinite(ctrl).all() and np.isfinite(info.forecast_mean).all():
            return ctrl, new_state, info
        if self._robust is None:
            twin = copy.copy(self)
            twin.params = dataclasses.replace(self.params, drop_non_finite=True)
            self._robust = twin._compiled()
        return self._robust(state, qpos, qvel, goal, key, index)

    def compiled(self) -> list:
        """The jitted programs behind ``step``, one per input layout used so far (tests read
        their ``_cache_size()``: one compilation each)."""
        return [packing.program for packing in self._cycle.packings.values()]


def next_state(spread: SpreadRule, state: ControllerState, ctrl, post_std, P) -> ControllerState:
    """Centre the next first guess on the applied command; the spread rule sets its sigma."""
    return ControllerState(center=ctrl, sigma=spread.next_sigma(state.sigma, post_std, P))


def cycle_info(post_std, sigma, Z_hat, Z_prior, rho, tracks=None,
               count_dropped: bool = False) -> CycleInfo:
    """``CycleInfo`` of a cycle: forecast positions/mean over the rollouts ``Z_hat`` (E, 12),
    the gain-health Gram matrix from the prior-drawn ensemble ``Z_prior`` (``weakest_singular``
    solves it on the host when read). ``tracks`` (E, N, 12), the whole forecast where a cycle
    keeps it anyway: its positions (E, N, 3) in place of the horizon's (the recording draws
    them as the members' predicted tracks; the default cycle keeps its program as it was).
    With ``count_dropped`` (the program for a cycle whose forecast was not finite,
    ``SamplingController.step``), also the count of rollouts that are not finite, and the mean
    and Gram matrix over the others."""
    dropped, Z_mean_over = 0, Z_hat
    if count_dropped:
        finite = jnp.all(jnp.isfinite(Z_hat), axis=1)                         # (E,)
        dropped = jnp.sum(~finite)
        Z_prior = kept_mean_filled(Z_prior, jnp.all(jnp.isfinite(Z_prior), axis=1))
        Z_mean_over = kept_mean_filled(Z_hat, finite)
    return CycleInfo(posterior_std=post_std, prior_sigma=sigma,
                     forecast_pos=Z_hat[:, POS] if tracks is None else tracks[..., POS],
                     forecast_mean=Z_mean_over.mean(axis=0),
                     spread_gram=whitened_gram(Z_prior, rho, jnp.asarray(ANGLE_MASK)),
                     dropped_members=dropped)
