"""A gradient-based nonlinear MPC peer of EMPC (``--controller nmpc``): direct multiple shooting
with CasADi, solved each control cycle by CasADi's SQP method with the qrqp QP solver.

The optimal control problem, on EMPC's horizon (N = ``horizon_steps`` periods of dT =
``control_period``) and objective (``baselines/common.py``):

    min over x_0..x_N, u_0..u_{N-1} of
        1/2 ||x_N - z||^2_{C_zz^-1} + 1/2 sum_k ||u_k - u_{k-1}||^2_{C_uu^-1}
    (with ``objective: trajectory``, the first term is 1/2 sum_{n=1..N} ||x_n - z_n||^2_{C_zz^-1},
    z_n the reference at the end of period n: EMPC's stacked M^traj)
    s.t.  x_0 = the measured state,  x_{k+1} = F(x_k, u_k),  lo <= u_k <= hi,

with x the paper's 12 variables, F ``substeps`` RK4 steps of the rigid-body dynamics over one
period (``nmpc_dynamics.py``), C_zz = diag(rho^2) and C_uu = sigma0^2 P P^T (P the vehicle's
perturbation basis), u_{-1} the previously applied command. The commands are piecewise constant,
one per shooting interval: the natural NMPC, where EMPC holds one command over the whole horizon.
The effort term penalises each interval's change from the one before; on the first interval that
is exactly EMPC's prior term around the previous command, and with N = 1 the whole objective is
EMPC's. For more than four actuators C_uu is singular; the directions outside P's range
(which change no thrust or torque on the shipped vehicles) get the same weight 1/sigma0^2 per
unit of command, so that the problem has one solution. Angle errors are wrapped by moving the
goal's angles to within pi of the measured ones, which keeps the objective smooth.

The solver: J is quadratic in the unknowns, so the Gauss-Newton Hessian (J's own, constant; the
dynamics' curvature left out) differs from the exact one by the constraints' curvature only
and costs nothing, where the exact one cost ~2 ms an evaluation on the 2-core AMD EPYC of
docs/nmpc.md. Thread CPU time per cycle there, median / p99 over the 100 s runs, Experiment 1
(2): SQP (qrqp) with Gauss-Newton 2.4 / 7.8 ms (6.4 / 10), SQP exact 4.9 / 9.5 (8.1 / 11),
IPOPT with Gauss-Newton 5.1 / 12 (8.2 / 13), IPOPT exact 7.1 / 18 (12 / 17); every variant
converged every cycle and flew the same settle time, overshoot and waypoint times. Hence
``solver = "sqp"`` and ``hessian = "gauss-newton"``; the others are options. Each solve starts
from the last solution shifted by one period (its last command held once more, its end state
integrated) with its multipliers shifted alike: 21 % fewer SQP iterations than the cold start
(``warm_start = false``: the measured state held, the last command) over the 100 s climb, 8 %
over the waypoints.

With an estimator (``estimator="enkf"``) the ensemble filter runs first each cycle, in its own
jitted call on the forecast's MJX engine (``estimating.host_filter``); the problem then starts
from the posterior mean state, and its dynamics take the parameters' posterior mean as NLP
parameters (``nmpc_dynamics.continuous_dynamics``, ``width``).

A solve that does not converge (``max_iter``, a failed line search, NaN from a vehicle tumbling
past pitch pi/2) still returns its last iterate's first command clipped to the ranges, or the
warm start's where that is not finite: never NaN. ``solve_log`` keeps each cycle's times,
convergence and iterations (``solve_stats.py``: the runner's ``solve_time_ms_*``,
``solver_failures``).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import NamedTuple

import jax
import numpy as np

from .controller_base import (ControllerParams, boolean, one_of, option, positive_int,
                              positive_number)
from .cycle_call import CycleInfo
from .estimation_settings import EstimationSettings
from .model import Vehicle
from .nmpc_dynamics import casadi_module, rk4_period
from .plant import steps_per_period
from .runtime import DEFAULT_OPTIONS, RuntimeOptions
from .state import ANGLE_MASK, free_joint_to_state, wrap_angle

SOLVERS = ("ipopt", "sqp")
HESSIANS = ("exact", "gauss-newton")


@dataclass(frozen=True)
class NMPCParams(ControllerParams):
    """NMPC's options, settable from ``controller_options``; rho and sigma0 are the run's, as
    EMPC's (``ensemble`` and the spread rule are unused: there is no ensemble)."""

    substeps: int = option(2, positive_int, "RK4 steps per control period in the transcription "
                           "(default: the forecast's grid, the largest step <= forecast_max_dt)")
    solver: str = option("sqp", one_of(*SOLVERS), "IPOPT (interior point) or CasADi's "
                         "sqpmethod with the qrqp QP solver")
    hessian: str = option("gauss-newton", one_of(*HESSIANS), "the objective's Hessian alone "
                          "(constant: Gauss-Newton, the dynamics' curvature left out) or the "
                          "Lagrangian's exact one")
    max_iter: int = option(100, positive_int, "solver iterations per cycle")
    tol: float = option(1e-7, positive_number, "the solver's convergence tolerance")
    warm_start: bool = option(True, boolean, "start each solve from the last solution shifted "
                              "by one period")
    control_period: float = 0.25       # dT, from the config
    horizon_steps: int = 4             # N, from the config
    per_period_goal: bool = False      # objective trajectory: a goal at every period's end

    @classmethod
    def config_defaults(cls, config) -> dict:
        return {"substeps": steps_per_period(config.forecast_max_dt, config.control_period)[0]}

    @classmethod
    def from_config(cls, config) -> "NMPCParams":
        casadi_module()                 # one line naming the extra when CasADi is missing
        params = super().from_config(config)
        return dataclasses.replace(params, control_period=config.control_period,
                                   horizon_steps=config.horizon_steps,
                                   per_period_goal=config.objective == "trajectory")


class NMPCState(NamedTuple):
    """What a cycle hands the next (NumPy): the applied command and the last solution."""

    center: np.ndarray   # (nu,) the applied command, u_{-1} of the next problem
    X: np.ndarray        # (N + 1, 12) the last solution's states
    U: np.ndarray        # (N, nu) its commands
    warm: bool           # whether X and U hold a solution to start from
    lam_x: np.ndarray = None    # (n_w,) the last solution's bound multipliers
    lam_g: np.ndarray = None    # (n_g,) its gap multipliers
    filter: object = None       # with an estimator: its ``estimating.EstimatingState``


@dataclass(frozen=True)
class _Problem:
    """The transcribed NLP of one vehicle and params (built once, ``_PROBLEMS``)."""

    solver: object       # casadi nlpsol: x0, p, lbx, ubx, lbg, ubg -> x, f, g, lam_x, lam_g
    step: object         # F(x, u) -> x after one period, for the warm start's extra interval
    cost: object         # J(w, p): the objective the solver minimises
    lbx: np.ndarray
    ubx: np.ndarray


_PROBLEMS: dict = {}     # (vehicle path, sha256, params, width) -> _Problem
_FILTERS: dict = {}      # (vehicle path, sha256, estimation, period, dt, integrator, E) -> call


def effort_weight(vehicle: Vehicle, sigma: float) -> np.ndarray:
    """L (k + nu, nu) with L^T L the pseudo-inverse of C_uu = sigma^2 P P^T plus, outside P's
    range, the identity over sigma^2: ||L du||^2 is EMPC's prior term, made positive definite."""
    P = np.asarray(vehicle.perturbation, float)                    # (nu, k)
    P_pinv = np.linalg.pinv(P)                                     # (k, nu)
    outside = np.eye(vehicle.nu) - P @ P_pinv                      # projector off P's range
    # the rows of L: P^+ (whitened directions), then the projector (nothing for nu = k)
    return np.vstack([P_pinv, outside]) / sigma                    # (k + nu, nu)


def build_problem(vehicle: Vehicle, p: NMPCParams, width: int = 0) -> _Problem:
    """Direct multiple shooting: w = [x_0..x_N (12 each), v_0..v_{N-1} (nu each)] with the
    commands scaled to their ranges, u = lo + (hi - lo) v, so that every vehicle's NLP is of
    the same size in its unknowns; parameters [x_meas, goal, u_prev], then with ``width`` the
    estimator's physical parameters (``width`` of them) the dynamics take."""
    ca = casadi_module()
    N, nu = p.horizon_steps, vehicle.nu
    model = rk4_period(vehicle, p.control_period, p.substeps, width)
    phys = ca.SX.sym("phys", width) if width else None
    F = (lambda x, u: model(x, u, phys)) if width else model   # noqa: E731
    lo, hi = vehicle.ctrl_lo, vehicle.ctrl_hi
    X = ca.SX.sym("X", 12, N + 1)
    V = ca.SX.sym("V", nu, N)
    goals = N if p.per_period_goal else 1
    x_meas, u_prev = ca.SX.sym("x0", 12), ca.SX.sym("u_prev", nu)
    goal = ca.SX.sym("z", 12, goals)                                # (12, N) or (12, 1)
    U = ca.DM(lo) + ca.diag(ca.DM(hi - lo)) @ V                     # (nu, N)
    L = ca.DM(effort_weight(vehicle, p.spread.sigma0))
    rho = ca.DM(np.asarray(p.rho, float))
    # whitened errors: the terminal state's, or every period's end against its goal
    J = sum(0.5 * ca.sumsqr((X[:, N - goals + 1 + j] - goal[:, j]) / rho) for j in range(goals))
    gaps = [X[:, 0] - x_meas]
    for k in range(N):
        du = U[:, k] - (u_prev if k == 0 else U[:, k - 1])
        J += 0.5 * ca.sumsqr(L @ du)
        gaps.append(X[:, k + 1] - F(X[:, k], U[:, k]))
    # in units of min(rho)^2: its gradient in metres, where the solvers' absolute tolerances
    # mean something (the minimiser is the same)
    J = J * float(np.min(p.rho)) ** 2
    w = ca.vertcat(ca.vec(X), ca.vec(V))
    par = ca.vertcat(x_meas, ca.vec(goal), u_prev, *([phys] if width else []))
    g = ca.vertcat(*gaps)
    nlp = {"x": w, "p": par, "f": J, "g": g}     # vec: column after column, x_0 first
    opts = _solver_options(p)
    if p.hessian == "gauss-newton":
        # J is quadratic in w: its Hessian is constant, the Lagrangian's without the gaps'
        lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", g.shape[0])
        H = lam_f * ca.hessian(J, w)[0]
        opts["hess_lag"] = ca.Function("gn", [w, par, lam_f, lam_g],
                                       [ca.triu(H) if p.solver == "ipopt" else H])
    solver = ca.nlpsol("nmpc", "ipopt" if p.solver == "ipopt" else "sqpmethod", nlp, opts)
    n_x = 12 * (N + 1)
    lbx = np.concatenate([np.full(n_x, -np.inf), np.zeros(nu * N)])
    ubx = np.concatenate([np.full(n_x, np.inf), np.ones(nu * N)])
    return _Problem(solver=solver, step=model, cost=ca.Function("J", [w, par], [J]), lbx=lbx,
                    ubx=ubx)


def _solver_options(p: NMPCParams) -> dict:
    # a tumbling vehicle past pitch pi/2 evaluates to NaN: a failed solve, counted, not a
    # screenful of warnings
    quiet = {"print_time": False, "error_on_fail": False, "show_eval_warnings": False}
    if p.solver == "ipopt":
        return {**quiet, "ipopt": {"print_level": 0, "sb": "yes", "max_iter": p.max_iter,
                                   "tol": p.tol, "acceptable_iter": 0,
                                   # the shifted solution and its multipliers are close: start
                                   # near the barrier's end rather than re-centre
                                   "warm_start_init_point": "yes", "mu_init": 1e-6,
                                   "warm_start_bound_push": 1e-9,
                                   "warm_start_mult_bound_push": 1e-9}}
    return {**quiet, "print_header": False, "print_iteration": False, "print_status": False,
            "qpsol": "qrqp", "max_iter": p.max_iter, "tol_pr": p.tol, "tol_du": p.tol,
            "qpsol_options": {"print_iter": False, "print_header": False,
                              "error_on_fail": False}}


class NMPC:
    """The NMPC peer with the controllers' interface (``controller_base.SamplingController``):
    ``init() -> state``, ``step(state, qpos, qvel, goal, key, index) -> (ctrl, state, info)``.
    Deterministic: the PRNG key is not used."""

    name = "nmpc"
    params_type = NMPCParams

    def __init__(self, vehicle: Vehicle, spec, params: NMPCParams,
                 options: RuntimeOptions = DEFAULT_OPTIONS,
                 estimation: EstimationSettings | None = None):
        self.vehicle, self.spec, self.params, self.options = vehicle, spec, params, options
        self.estimation = estimation if estimation is not None and estimation.on else None
        width = self.estimation.params.width if self.estimation else 0
        key = (vehicle.path, vehicle.sha256, params, width)
        if key not in _PROBLEMS:
            _PROBLEMS[key] = build_problem(vehicle, params, width)
        self.problem = _PROBLEMS[key]
        self._filter = None
        if self.estimation is not None:     # one jitted filter per configuration, as _PROBLEMS
            from .estimating import host_filter
            args = (self.estimation, spec.control_period, spec.max_dt, spec.integrator,
                    self.filter_members)
            key = (vehicle.path, vehicle.sha256, *args)
            if key not in _FILTERS:
                _FILTERS[key] = host_filter(vehicle, *args)
            self._filter = _FILTERS[key]
        self.solve_log: dict[int, dict] = {}   # cycle index -> that cycle's solve (``step``)

    @property
    def filter_members(self) -> int:
        """The estimator's ensemble size (the run's E unless set)."""
        return self.estimation.members(self.params.ensemble) if self.estimation else 0

    @property
    def rollouts_per_cycle(self) -> int:
        """One shooting trajectory (and its derivatives) per solver iteration."""
        return 1

    def init(self) -> NMPCState:
        """The first cycle's state (trim, nothing to warm-start from); clears ``solve_log``, so
        that it holds one run's cycles (a repeated index keeps its last solve)."""
        self.solve_log = {}
        N, nu = self.params.horizon_steps, self.vehicle.nu
        trim = np.asarray(self.vehicle.trim, float)
        filter_state = None
        if self.estimation is not None:
            from .controller_base import ControllerState
            from .estimating import initial_state
            dtype = np.dtype(jax.numpy.result_type(float))
            filter_state = initial_state(ControllerState(trim.astype(dtype), np.zeros((), dtype)),
                                         self.estimation, self.filter_members)._replace(
                                             control=None)
        return NMPCState(center=trim, X=np.zeros((N + 1, 12)), U=np.tile(trim, (N, 1)),
                         warm=False, filter=filter_state)

    def initial_guess(self, state: NMPCState, x0: np.ndarray, *phys):
        """(X (N+1, 12), U (N, nu)) to start the solve from: the last solution shifted by one
        period, its last command held once more; else x0 held and the last command. ``phys``:
        the estimated parameters, where the problem takes them."""
        N = self.params.horizon_steps
        if not (state.warm and self.params.warm_start):
            return np.tile(x0, (N + 1, 1)), np.tile(state.center, (N, 1))
        U = np.vstack([state.U[1:], state.U[-1:]])
        last = np.asarray(self.problem.step(state.X[-1], state.U[-1], *phys)).ravel()
        X = np.vstack([state.X[1:], last])
        # the measured angles come wrapped to (-pi, pi]: keep the guess on their branch
        turns = np.round((x0 - X[0]) / (2 * math.pi)) * ANGLE_MASK
        X = X + 2 * math.pi * turns
        X[0] = x0
        if not np.all(np.isfinite(X)):
            return np.tile(x0, (N + 1, 1)), U
        return X, U

    def initial_duals(self, state: NMPCState):
        """The last solution's multipliers shifted as ``initial_guess`` shifts the primal
        (zeros without one): IPOPT's warm start needs both, qrqp's active set starts from them."""
        N, nu = self.params.horizon_steps, self.vehicle.nu
        n_x = 12 * (N + 1)
        if not (state.warm and self.params.warm_start) or state.lam_g is None:
            return np.zeros(n_x + N * nu), np.zeros(n_x)
        lam_g = np.concatenate([state.lam_g[12:], state.lam_g[-12:]])     # (12 (N + 1),)
        lam_x = np.concatenate([state.lam_x[:n_x], state.lam_x[n_x + nu:], state.lam_x[-nu:]])
        return lam_x, lam_g

    def step(self, state: NMPCState, qpos, qvel, goal, key=None, index: int = 0):
        """One solve from the plant's qpos/qvel; returns (ctrl (nu,), state, info)."""
        start, cpu = time.perf_counter(), time.thread_time()
        v, p, prob = self.vehicle, self.params, self.problem
        N, nu = p.horizon_steps, v.nu
        qpos, qvel = np.asarray(qpos, float), np.asarray(qvel, float)
        x0 = free_joint_to_state(qpos[v.qpos_adr:v.qpos_adr + 7],
                                 qvel[v.qvel_adr:v.qvel_adr + 6])       # (12,)
        extra, estimate, filter_state = [], None, state.filter
        if self._filter is not None:      # plan from the filter's posterior mean
            key = jax.random.key(0) if key is None else key
            y = x0.astype(filter_state.applied.dtype)
            filter_state, estimate = self._filter(filter_state, y, key, index)
            # NumPy between cycles, as every controller's state (``cycle_call.jit_cycle``): the
            # next call's inputs then match the first's, one compilation
            filter_state = jax.tree.map(np.asarray, filter_state)
            estimate = jax.tree.map(lambda a: np.asarray(a, float), estimate)
            x0 = estimate.state
            phys = self.estimation.params.nominal.copy()
            phys[list(self.estimation.params.columns)] = estimate.params
            extra = [phys]
        goal = np.array(goal, float).reshape(-1, 12)            # (1, 12) or (N, 12)
        # each goal's angles within pi of the state before it (the measured one, then the
        # last goal's): the wrapped error, smoothly
        last = x0
        for j in range(goal.shape[0]):
            goal[j] = last = np.where(ANGLE_MASK, last + wrap_angle(goal[j] - last), goal[j])
        X0, U0 = self.initial_guess(state, x0, *extra)
        span = v.ctrl_hi - v.ctrl_lo
        w0 = np.concatenate([X0.ravel(), ((U0 - v.ctrl_lo) / span).ravel()])
        w0[12 * (N + 1):] = np.clip(w0[12 * (N + 1):], 0.0, 1.0)
        lam_x, lam_g = self.initial_duals(state)
        sol = prob.solver(x0=w0, p=np.concatenate([x0, goal.ravel(), state.center, *extra]),
                          lbx=prob.lbx, ubx=prob.ubx, lbg=0.0, ubg=0.0, lam_x0=lam_x,
                          lam_g0=lam_g)
        stats = prob.solver.stats()
        w = np.asarray(sol["x"]).ravel()
        if not np.all(np.isfinite(w)):          # keep the warm start: never a NaN command
            w = w0
        X = w[:12 * (N + 1)].reshape(N + 1, 12)                          # (N + 1, 12)
        U = v.ctrl_lo + span * np.clip(w[12 * (N + 1):].reshape(N, nu), 0.0, 1.0)   # (N, nu)
        ctrl = U[0].copy()
        self.solve_log[int(index)] = {
            "ms": (time.perf_counter() - start) * 1e3,
            "cpu_ms": (time.thread_time() - cpu) * 1e3, "success": bool(stats["success"]),
            "iterations": int(stats.get("iter_count", -1)),
            "status": str(stats.get("return_status", ""))}
        info = CycleInfo(posterior_std=np.zeros(nu), prior_sigma=float(p.spread.sigma0),
                         forecast_pos=X[-1:, :3], forecast_mean=X[-1], estimate=estimate)
        lam_x, lam_g = np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel()
        if not (np.all(np.isfinite(lam_x)) and np.all(np.isfinite(lam_g))):
            lam_x, lam_g = None, None
        if filter_state is not None:      # the filter forecasts with the command flown
            filter_state = filter_state._replace(applied=ctrl.astype(filter_state.applied.dtype))
        return ctrl, NMPCState(center=ctrl, X=X, U=U, warm=True, lam_x=lam_x, lam_g=lam_g,
                               filter=filter_state), info
