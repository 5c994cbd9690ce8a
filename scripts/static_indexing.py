"""A lever measured and not kept: the forecast's dynamics with every gather and scatter by
compile-time-constant indices rewritten as static slices, additions and concatenations.

MJX indexes its model's arrays with NumPy index arrays (body parents, dof addresses, actuator
sites), so one evaluation of the paper's quadrotor traces 82 gathers and 10 scatters whose
indices are constants, 45 and 7 of them on the state (the rest on the model's constants); on a
GPU a gather roots a kernel (27 of the 161 in the one-step cycle's program are gather fusions)
and a scatter ends one. ``static_indexing(fn)`` re-traces ``fn``, folds everything computed from
constants (the index arithmetic, the model's own gathers) and replaces the state's gathers and
scatters with static slices of their flattened operands: no gather or scatter is left, and the
evaluation's jaxpr shrinks from ~4100 to ~2600 equations. The result equals the original to
float32 round-off (checked here on random states).

    python scripts/static_indexing.py --check
    python scripts/static_indexing.py [--static] bench forecast -E 1024 --integrator rk6 ...

The second form runs ``empc-mj`` with the forecast's dynamics rewritten (``--static``) or not.
Measured on an H100 (BENCHMARKS.md): the forecast took longer (0.83-0.91 against 0.62-0.75 ms at
E = 1024) and the cycle did not change, so the package does not use it.
"""

from __future__ import annotations

import collections
import contextlib
import sys

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.extend import core as jcore

MAX_PIECES = 64   # more slices than this: keep the original operation


def _concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _runs(indices) -> list[tuple[int, int]]:
    """Maximal runs of consecutive indices, as (start, stop)."""
    runs: list[list[int]] = []
    for i in map(int, indices):
        if runs and i == runs[-1][1]:
            runs[-1][1] += 1
        else:
            runs.append([i, i + 1])
    return [tuple(r) for r in runs]


def _join(pieces):
    return pieces[0] if len(pieces) == 1 else lax.concatenate(pieces, 0)


def static_gather(operand, indices, params):
    """The gather as slices of the flat operand, or None where that does not pay."""
    with jax.ensure_compile_time_eval():   # which flat element each output element reads
        source = jnp.arange(operand.size, dtype=jnp.int32).reshape(operand.shape)
        flat = np.asarray(lax.gather_p.bind(source, jnp.asarray(indices),
                                            **{**params, "fill_value": -1})).ravel()
    runs = _runs(flat)
    if (flat < 0).any() or len(runs) > MAX_PIECES:
        return None
    shape = jax.eval_shape(lambda o: lax.gather_p.bind(o, indices, **params), operand).shape
    whole = operand.reshape(-1)
    return _join([lax.slice_in_dim(whole, a, b) for a, b in runs]).reshape(shape)


def static_scatter(name, operand, indices, updates, params):
    """The scatter (set or add) as slices and sums of the flat operands, or None."""
    n_up = int(np.prod(updates.shape))
    with jax.ensure_compile_time_eval():   # where each update element lands: (n_up, operand.size)
        unit = jnp.eye(n_up, dtype=jnp.float32).reshape(n_up, *updates.shape)
        zeros = jnp.zeros(operand.shape, jnp.float32)
        lands = jax.vmap(lambda one: lax.scatter_add_p.bind(zeros, jnp.asarray(indices), one,
                                                            **params))(unit)
        lands = np.asarray(lands).reshape(n_up, -1)
    sources = [np.nonzero(lands[:, t])[0] for t in range(lands.shape[1])]
    if not np.isin(lands, (0.0, 1.0)).all() or (name == "scatter"
                                                 and any(len(s) > 1 for s in sources)):
        return None
    old, new = operand.reshape(-1), updates.reshape(-1)
    pieces, t = [], 0
    while t < len(sources):
        if not len(sources[t]):                  # untouched elements: one slice per run
            start = t
            while t < len(sources) and not len(sources[t]):
                t += 1
            pieces.append(lax.slice_in_dim(old, start, t))
            continue
        value = sum(lax.slice_in_dim(new, int(i), int(i) + 1) for i in sources[t])
        if name == "scatter-add":
            value = lax.slice_in_dim(old, t, t + 1) + value
        pieces.append(value.astype(operand.dtype))
        t += 1
    return None if len(pieces) > MAX_PIECES else _join(pieces).reshape(operand.shape)


def _evaluate(jaxpr, consts, args, counts):
    env = {}
    read = lambda v: v.val if isinstance(v, jcore.Literal) else env[v]   # noqa: E731
    env.update(zip(jaxpr.constvars, consts))
    env.update(zip(jaxpr.invars, args))
    for eqn in jaxpr.eqns:
        ins, name, outs = [read(v) for v in eqn.invars], eqn.primitive.name, None
        if name == "jit":                                     # inline, to reach what is inside
            inner = eqn.params["jaxpr"]
            outs = _evaluate(inner.jaxpr, inner.consts, ins, counts)
        elif name == "gather" and _concrete(ins[1]) and not _concrete(ins[0]):
            out = static_gather(ins[0], ins[1], eqn.params)
            outs = None if out is None else [out]
        elif name in ("scatter", "scatter-add") and _concrete(ins[1]) \
                and not all(map(_concrete, ins)):
            out = static_scatter(name, *ins, eqn.params)
            outs = None if out is None else [out]
        if outs is not None and name != "jit":
            counts[name] += 1
        if outs is None:                       # as it is; folded now where all inputs are known
            fold = all(map(_concrete, ins))
            with jax.ensure_compile_time_eval() if fold else contextlib.nullcontext(), \
                    eqn.ctx.manager:
                outs = eqn.primitive.bind(*ins, **eqn.primitive.get_bind_params(eqn.params))
            outs = outs if eqn.primitive.multiple_results else [outs]
        env.update(zip(eqn.outvars, outs))
    return [read(v) for v in jaxpr.outvars]


def static_indexing(fn):
    """``fn`` with its gathers and scatters by constant indices as static slices (the same
    values); ``wrapped.counts`` says how many of each were rewritten at the last trace."""
    def wrapped(*args):
        leaves, tree = jax.tree.flatten(args)
        specs = [jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x)) for x in leaves]
        closed, shape = jax.make_jaxpr(lambda *xs: fn(*jax.tree.unflatten(tree, xs)),
                                       return_shape=True)(*specs)
        wrapped.counts = collections.Counter()
        out = _evaluate(closed.jaxpr, closed.consts, leaves, wrapped.counts)
        return jax.tree.unflatten(jax.tree.structure(shape), out)
    return wrapped


def check() -> int:
    """The rewritten dynamics against the original on random states of the paper's quadrotor."""
    import mujoco

    from empc_mj.dynamics import make_qacc, mjx
    from empc_mj.model import DEFAULT_MODEL, analyse
    mx = mjx.put_model(mujoco.MjModel.from_xml_path(analyse(DEFAULT_MODEL).path))
    qacc, rest = make_qacc(mx, applied=False), mjx.make_data(mx)

    def f(q, v, u):
        return qacc(rest.replace(qpos=q, qvel=v, ctrl=u))
    g = static_indexing(f)
    rng = np.random.default_rng(0)
    q = rng.normal(size=(64, 7)).astype(np.float32)
    q[:, 3:] /= np.linalg.norm(q[:, 3:], axis=1, keepdims=True)
    v = rng.normal(size=(64, 6)).astype(np.float32)
    u = rng.uniform(0, 5, (64, 4)).astype(np.float32)
    want, got = jax.jit(jax.vmap(f))(q, v, u), jax.jit(jax.vmap(g))(q, v, u)
    err = float(jnp.abs(got - want).max() / jnp.abs(want).max())
    print(f"rewritten: {dict(g.counts)}; largest difference {err:.1e} of the largest qacc")
    return 0 if err < 1e-5 else 1


def main(argv: list[str]) -> int:
    if argv[:1] == ["--check"]:
        return check()
    import empc_mj.forecast as forecast
    if argv[:1] == ["--static"]:
        argv, plain = argv[1:], forecast.make_qacc
        forecast.make_qacc = lambda *a, **k: static_indexing(plain(*a, **k))
    from empc_mj.cli import main as cli
    return cli(argv)


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
