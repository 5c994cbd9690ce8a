"""The N-step ensemble forecast: batched MJX rollouts with a zero-order hold.

    x_N = F_N(x_0, u_0) = F(... F(F(x_0, u_0), u_0) ..., u_0)         (paper: N-step forecast)
    z_N = g(x_N, u_0)                                                  (performance projection)

Each member's command is held for the whole horizon of N control periods; the forecast integrates
``substeps`` steps per period, with an explicit Runge-Kutta method of ``integrate.py`` over MJX's
dynamics (``dynamics.py``; ``integrator="rk4"``, the default, or the sixth-order ``"rk6"``) or
with ``mjx.step`` and the model's own integrator (``integrator="mjx"``), the latter on either of
MJX's implementations (``impl``: JAX, or MuJoCo Warp with the optional ``warp`` extra). A step
longer than the control period (``max_dt``) spans whole periods (``ForecastSpec``), and the
states are then kept at the step ends only. ``jax.vmap`` runs the members side by side,
``lax.scan`` marches over the periods (or the steps that span them); on the CPU the members are
split in equal shares over the cores as JAX devices (``runtime.member_mesh``,
``jax.shard_map``), since one compiled program runs on one core. The per-period states are
returned, not only the terminal one, so that trajectory tracking (the paper's M^traj) can use
the same rollouts (it needs ``max_dt`` below two periods).
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
from typing import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax.sharding import PartitionSpec as P

with contextlib.redirect_stdout(io.StringIO()):   # MJX prints a notice when warp is absent
    from mujoco import mjx

from .dynamics import make_qacc
from .errors import UserError
from .integrate import TABLEAUS, JointLayout, rk_step
from .model import Vehicle
from .forecast_spec import IMPLS, INTEGRATORS, ForecastSpec  # noqa: F401  (re-exported)
from .runtime import load_mjx, member_mesh
from .state import free_joint_to_state


CPU_BATCH = 2048   # members per vmapped batch on the CPU backend (see ``forecast``)
# Up to CPU_BATCH members the CPU forecast loops over the Runge-Kutta stages (``rk_step``'s
# ``loop_stages``): one traced evaluation of the dynamics instead of one per stage, so a cold
# trace and compile of the cycle takes ~40 % less (E = 16: 23 -> 14 s; E = 64: 24-29 -> 13 s;
# Experiment 1's E = 100: 9.9 -> 6.6 s). The run's cost is nothing from E = 64 on (faster
# there), up to ~0.7 ms a cycle at E = 16, which a run repays only after ~10^4 cycles; ~8 % in
# the batched forecast above CPU_BATCH (E = 4096), where a run of many cycles outweighs a few
# seconds of compile. A GPU keeps the unrolled stages (fewer loop iterations, each a round of
# launches).
STAGE_LOOP_MAX_E = CPU_BATCH


def loops_stages(members: int) -> bool:
    """Whether a forecast of ``members`` rollouts loops over the RK stages (a compile-time
    choice on the CPU backend, above)."""
    return jax.default_backend() == "cpu" and members <= STAGE_LOOP_MAX_E


def mjx_overrides(model: mujoco.MjModel) -> list[str]:
    """Make ``model`` usable by MJX in place; one line per change, for the user.

    MJX integrates with Euler or RK4 (and implicitfast without fluid drag); it rejects
    ``implicit``, and ``implicitfast`` with fluid drag (``<option density/viscosity>``). Such
    models are forecast with RK4, which is explicit but accurate at the forecast's step for a
    free-flying vehicle (no stiff contacts or damping). The plant keeps the model's own options.
    """
    notes = []
    integ = model.opt.integrator
    fluid = model.opt.density > 0 or model.opt.viscosity > 0 or bool(np.any(model.opt.wind))
    if integ == mujoco.mjtIntegrator.mjINT_IMPLICIT or (
            integ == mujoco.mjtIntegrator.mjINT_IMPLICITFAST and fluid):
        name = mujoco.mjtIntegrator(integ).name.removeprefix("mjINT_").lower()
        why = " with fluid drag" if integ == mujoco.mjtIntegrator.mjINT_IMPLICITFAST else ""
        notes.append(f"forecast: MJX has no {name} integrator{why}; the forecast uses RK4 "
                     "(the plant keeps the model's own)")
        model.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    return notes


def forecast_model(vehicle: Vehicle, spec: ForecastSpec) -> mujoco.MjModel:
    """The controller's copy of the model: the plant's model on the forecast's time grid (with
    ``mjx_overrides``). With ``integrator="mjx"`` MJX's RK4 before mujoco-mjx 4.1 advances the
    free joint's quaternion to second order, C MuJoCo's to fourth: at 50 ms steps the 1 s
    forecast sits ~3e-5 m from the plant (from 4.1 both are fourth order); the default ``"rk4"``
    sits ~4e-6 m away at 125 ms steps (see integrate.py)."""
    model = mujoco.MjModel.from_xml_path(vehicle.path)
    model.opt.timestep = spec.dt
    mjx_overrides(model)
    return model


def put_forecast_model(model: mujoco.MjModel, spec: ForecastSpec, path: str):
    """(mjx.Model, None) for MJX's JAX implementation, (mjx.Model, mjx.Data at rest) for MuJoCo
    Warp, whose data is made from the MjModel, outside any trace. Errors are one ``UserError``
    line: an unknown or uninstalled implementation, or a model MJX cannot take."""
    if spec.impl not in IMPLS:
        raise UserError(f"unknown forecast impl {spec.impl!r} ({' or '.join(IMPLS)})")
    warp = spec.impl == "warp"
    if warp and spec.integrator != "mjx":
        raise UserError("forecast impl 'warp' runs mjx.step with the model's integrator: "
                        "use integrator 'mjx'")
    if warp and importlib.util.find_spec("warp") is None:
        raise UserError("forecast impl 'warp' needs warp-lang: pip install 'empc-mj[warp]'")
    if warp and not load_mjx(with_warp=True):
        raise UserError("forecast impl 'warp': MJX was imported without MuJoCo Warp in this "
                        "process (runtime.load_mjx); run it in a process of its own")
    if warp:
        import warp as wp
        wp.config.log_level = wp.LOG_WARNING   # no line per module on stdout (bench --json's)
    try:
        mx = mjx.put_model(model, impl=spec.impl)
        return mx, (mjx.make_data(model, impl="warp") if warp else None)
    except Exception as exc:
        msg = " ".join(str(exc).split())
        by = "MuJoCo Warp" if warp else "MJX"
        raise UserError(f"{path}: the MJX forecast cannot use this model "
                        f"(unsupported by {by}: {msg})") from None


def make_forecast(vehicle: Vehicle, spec: ForecastSpec, parametric: bool = False) -> Callable:
    """Return ``forecast(qpos, qvel, U, phys=None) -> states`` (pure, jit-able).

    qpos (nq,), qvel (nv,): the plant's state now.  U (E, nu): one held command per member, or
    (E, K, nu): K piecewise-constant commands, knot k over periods [k, k + 1) N / K (the segment
    a whole number of kept states: ``RunConfig`` checks it).
    states (E, outputs, 12): the paper's state at the end of each control period (of each step
    when a step spans several periods, ``ForecastSpec``); the last is the horizon's.

    ``parametric``: each member also carries its own physical parameters, phys (E', 11) or
    (E', 11 + nu)
    (``estimation_settings.PHYSICAL``: an external wrench, mass, thrust and COM), as batched
    ``mjx.Model`` fields (``ensemble_model.member_qacc``); member e takes row e mod E' (the
    estimator's members paired with the controls). ``phys=None`` there is the nominal model.
    RK integrators only: the wrench's torque is rotated by each stage's attitude.
    """
    if parametric:
        if spec.integrator not in TABLEAUS or spec.impl != "jax":
            raise UserError("an estimating controller's forecast needs forecast_integrator "
                            f"{' or '.join(TABLEAUS)} on MJX's JAX implementation")
        from .ensemble_model import NOMINAL, member_base_model, member_qacc
        model = member_base_model(vehicle)      # the members' COM offsets act in full
        model.opt.timestep = spec.dt
        mjx_overrides(model)
    else:
        model = forecast_model(vehicle, spec)
    mx, data_rest = put_forecast_model(model, spec, vehicle.path)
    qa, va, substeps = vehicle.qpos_adr, vehicle.qvel_adr, spec.substeps
    if spec.dynamics not in ("lean", "forward"):
        raise UserError(f"unknown forecast dynamics {spec.dynamics!r} (lean or forward)")
    runge_kutta = spec.integrator in TABLEAUS
    if runge_kutta:
        qacc = make_qacc(mx, unroll=spec.dynamics == "lean", applied=False)  # no applied forces
        layout, dt = JointLayout(model), spec.dt
    elif spec.integrator != "mjx":
        raise UserError(f"unknown forecast integrator {spec.integrator!r} "
                        f"({', '.join(INTEGRATORS)})")

    def member(qpos, qvel, ctrl, phys, loop):   # (nq,), (nv,), (nu,) or (K, nu), (11,) or None
        knotted = ctrl.ndim == 2                 # K piecewise-constant commands over the horizon
        rest = mjx.make_data(mx) if data_rest is None else data_rest
        data0 = rest.replace(qpos=qpos, qvel=qvel, ctrl=ctrl[0] if knotted else ctrl)
        if runge_kutta:
            f = qacc if phys is None else member_qacc(mx, model, vehicle, phys)

            # Only (qpos, qvel) evolve: carry them alone, so no other field of mjx.Data rides
            # through the loops (each carried buffer is copied per iteration on a GPU).
            def substep_from(d0):
                def substep(_, qv):
                    d = rk_step(f, layout, d0.replace(qpos=qv[0], qvel=qv[1]), dt, loop,
                                spec.integrator)
                    return d.qpos, d.qvel
                return substep
            substep = substep_from(data0)
            carry0, unpack = (qpos, qvel), lambda qv: qv          # noqa: E731
        else:                                                # mjx.step also advances time, act...
            substep = lambda _, d: mjx.step(mx, d)               # noqa: E731
            carry0, unpack = data0, lambda d: (d.qpos, d.qvel)   # noqa: E731

        def period(carry, _):
            carry = jax.lax.fori_loop(0, substeps, substep, carry, unroll=spec.unroll > 1)
            q, v = unpack(carry)
            return carry, free_joint_to_state(q[qa:qa + 7], v[va:va + 6])

        def knotted_period(carry, u):            # u (nu,): the command over this kept state
            step = substep_from(data0.replace(ctrl=u)) if runge_kutta else substep
            carry = carry if runge_kutta else carry.replace(ctrl=u)
            carry = jax.lax.fori_loop(0, substeps, step, carry, unroll=spec.unroll > 1)
            q, v = unpack(carry)
            return carry, free_joint_to_state(q[qa:qa + 7], v[va:va + 6])

        if not knotted:
            _, states = jax.lax.scan(period, carry0, None, length=spec.outputs,
                                     unroll=spec.unroll)
        else:     # knot k holds over periods [k, k + 1) * N / K (a kept state within one knot)
            knot = (np.arange(spec.outputs) * spec.periods_per_step) // (spec.periods
                                                                         // ctrl.shape[0])
            _, states = jax.lax.scan(knotted_period, carry0, ctrl[knot], unroll=spec.unroll)
        return states                                        # (outputs, 12)

    def members(qpos, qvel, U, loop):       # (E', nu) or ((E', nu), (E', 11)) -> (E', outputs, 12)
        one = ((lambda b: member(b[0], b[1], b[2], None, loop)) if not parametric  # noqa: E731
               else lambda b: member(b[0], b[1], b[2][0], b[2][1], loop))
        n = (U if not parametric else U[0]).shape[0]
        # The shared initial state enters batched, as the loops' carry would become: vmap then
        # batches each loop's body once, where a carry that starts unbatched has it batched
        # twice at every level of nesting (8 times for the stage loop's dynamics); the same
        # program, a fraction of the trace.
        batch = (jnp.broadcast_to(qpos, (n, *qpos.shape)),
                 jnp.broadcast_to(qvel, (n, *qvel.shape)), U)
        if jax.default_backend() == "cpu" and n > CPU_BATCH:
            # XLA's CPU runtime was seen to stall (idle, never returning) on this forecast at
            # E >= ~4000; batches of CPU_BATCH members run fine and no slower per member.
            return jax.lax.map(one, batch, batch_size=CPU_BATCH)
        return jax.vmap(one)(batch)

    def forecast(qpos, qvel, U, phys=None):
        # float32 unless x64 is enabled; MuJoCo Warp computes in float32 only
        dtype = jnp.result_type(float) if data_rest is None else data_rest.qpos.dtype
        qpos, qvel, U = (jnp.asarray(a, dtype) for a in (qpos, qvel, U))
        E = U.shape[0]
        if parametric:            # member e takes parameter row e mod E' (the pairing)
            phys = (jnp.broadcast_to(jnp.asarray(NOMINAL, dtype), (1, len(NOMINAL)))
                    if phys is None else jnp.asarray(phys, dtype))
            phys = phys[jnp.arange(E) % phys.shape[0]]                    # (E, 11)
        elif phys is not None:
            raise ValueError("this forecast was made without parameters (parametric=False)")
        loop = loops_stages(E)
        mesh = member_mesh(E) if spec.impl == "jax" else None
        batch = (U, phys) if parametric else U
        if mesh is None:
            return members(qpos, qvel, batch, loop)          # (E, outputs, 12)
        # One share of the members per CPU device (the host's cores, runtime.use_cpu_cores),
        # padded with copies of member 0 to equal shares; members are independent.
        pad = -E % mesh.size
        batch = jax.tree.map(lambda a: jnp.concatenate(
            [a, jnp.broadcast_to(a[:1], (pad, *a.shape[1:]))]) if pad else a, batch)
        # (check_vma=False: the initial state is the same on every device, the members'
        # states differ; nothing inside communicates, so there is nothing to check.)
        split = jax.shard_map(lambda q, v, b: members(q, v, b, loop), mesh=mesh,
                              in_specs=(P(), P(), P("members")), out_specs=P("members"),
                              check_vma=False)
        # The states gathered to every device in one step: what follows (the update, a
        # few reductions over E) then runs whole on each, with no further exchanges.
        replicated = jax.sharding.NamedSharding(mesh, P())
        return jax.lax.with_sharding_constraint(split(qpos, qvel, batch)[:E], replicated)

    return forecast
