"""The compiled EMPC cycle and its call (``cycle_call``): one compilation per configuration,
the index folded in on the device, host values back, the diagnostic solved when read, the
pinned transfers bit for bit.

What is checked here is the call around the cycle, so the cycle plans on the stand-in forecast
(``standin.py``, the hover's double integrator): EMPC's own sample, update and selection, at a
small fraction of the MJX forecast's compile. The MJX forecast and the closed loop on it are
checked in test_forecast.py, test_closed_loop.py and the runs."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from empc_mj import controller as C
from empc_mj import cycle_call, runtime
from empc_mj.forecast import ForecastSpec
from empc_mj.model import analyse
from empc_mj.runtime import RuntimeOptions
from empc_mj.state import state_to_free_joint

from standin import linear_forecast, with_linear_forecast

X0 = np.array([0.3, -0.2, 1.5, 0.2, -0.15, 0.7, 0.8, -0.4, 0.3, 0.3, -0.2, 0.25])  # tilted, moving
EMPC = with_linear_forecast(C.EMPC)      # one class: one compile cache entry per configuration


def test_empc_cycle_compiles_once(vehicle, caplog):
    """Repeated cycles with new states, goals and keys reuse one compiled cycle (JAX's own
    cache holds one executable, and its compile log stays silent); a second controller with the
    same configuration shares it."""
    params = C.EMPCParams(ensemble=16)
    spec = ForecastSpec(control_period=0.25, periods=4, max_dt=0.125)   # the climb default
    ctl = EMPC(vehicle, spec, params)
    st = ctl.init()
    rng = np.random.default_rng(3)
    qpos, qvel = state_to_free_joint(X0)
    ctl.step(st, qpos, qvel, np.zeros(12), jax.random.key(99))          # compiled here at most
    caplog.set_level("DEBUG")
    with jax.log_compiles(True):
        for i in range(4):
            qpos, qvel = state_to_free_joint(X0 + rng.normal(scale=0.05, size=12))
            goal = np.zeros(12)
            goal[:3] = rng.normal(size=3)
            ctrl, st, info = ctl.step(st, qpos, qvel, goal, jax.random.key(i), i)
            assert ctrl.shape == (4,) and np.all(np.isfinite(ctrl))
            assert np.all(ctrl >= vehicle.ctrl_lo) and np.all(ctrl <= vehicle.ctrl_hi)
            # The diagnostic comes back as host values: the Gram matrix and its 4th singular
            # value. G is computed as S^T S, symmetric by construction up to the order of the
            # sums: a few float32 ulps (eps 1.2e-7) of its largest entry.
            G = info.spread_gram
            assert isinstance(G, np.ndarray) and G.shape == (12, 12)
            np.testing.assert_allclose(G, G.T, rtol=0, atol=1e-6 * np.abs(G).max())
            sv = np.sqrt(np.clip(np.linalg.eigvalsh(G), 0, None))[::-1]
            assert isinstance(info.weakest_singular, float)
            assert info.weakest_singular == pytest.approx(sv[3], rel=1e-9) and sv[3] > 1.0
        twin = EMPC(analyse(vehicle.path), spec, params)   # new Vehicle object
        twin.step(twin.init(), qpos, qvel, goal, jax.random.key(99))
        twin.step(st, qpos, qvel, goal, jax.random.key(100))
    assert twin._cycle is ctl._cycle
    assert [fn._cache_size() for fn in ctl.compiled()] == [1]
    assert not [r for r in caplog.records if "ompil" in r.getMessage()], caplog.text


def pure_cycle(ctl):
    """The controller's cycle compiled on its own, as ``step`` compiles it (``runtime.jit``: the
    same XLA options), without the call's packing."""
    return runtime.jit(ctl.build_cycle(ctl._shared()), ctl.options)


def test_cycle_folds_the_index_in_and_returns_host_values(vehicle):
    """``step(..., key, index)`` runs the pure cycle with ``fold_in(key, index)`` (folded on the
    device) and returns the command and what the closed loop logs as NumPy values, equal to the
    pure cycle's own outputs.

    The two are separate compilations of one computation (the packing adds bit-casts and a
    concatenation around it), so XLA may fuse and order the forecast's float32 sums
    differently: an ulp or two of the terminal states (eps 1.2e-7 relative, ~2e-7 m at the
    1.5 m positions). The update divides the members' spread by rho = 1e-3 and applies gains of
    sigma^2 / (sigma^2 + 1) in those units, so an ulp of forecast moves the command by up to
    ~200 ulps of a 5 N command (ulp 4.8e-7 N): 1e-4 N. The spread, the mean and the Gram
    matrix are sums over 16 members of such values: a few ulps each relative to their size."""
    params = C.EMPCParams(ensemble=16)
    spec = ForecastSpec(control_period=0.25, periods=4, max_dt=0.125)   # shares the compile above
    ctl = EMPC(vehicle, spec, params)
    qpos, qvel = state_to_free_joint(X0)
    goal = np.zeros(12)
    goal[:3] = X0[:3] + 1.0
    st, key = ctl.init(), jax.random.key(11)
    ctrl, new, info = ctl.step(st, qpos, qvel, goal, key, 7)
    pure = pure_cycle(ctl)                                  # compiled once for the three below
    ref_ctrl, ref_new, ref = pure(st, qpos, qvel, goal, jax.random.fold_in(key, 7))
    print("step vs pure cycle: ctrl", np.abs(ctrl - ref_ctrl).max(),
          "post std", np.abs(info.posterior_std - ref.posterior_std).max(),
          "mean", np.abs(info.forecast_mean - ref.forecast_mean).max(),
          "pos", np.abs(np.asarray(info.forecast_pos) - ref.forecast_pos).max(),
          "gram", np.abs(info.spread_gram - ref.spread_gram).max() / np.abs(ref.spread_gram).max())
    np.testing.assert_allclose(ctrl, ref_ctrl, rtol=0, atol=1e-4)
    assert isinstance(info.posterior_std, np.ndarray) and info.posterior_std.shape == (4,)
    # A spread of ~1e-3 N among ~5 N commands: it inherits the commands' 1e-4 N.
    np.testing.assert_allclose(info.posterior_std, ref.posterior_std, rtol=0, atol=1e-4)
    # The prior's sigma is the state's, copied through: exact.
    assert info.prior_sigma == float(st.sigma)
    # The new state and the forecast's summary travel through the one host vector (bit-cast
    # floats): host arrays of the compute dtype, equal to the pure cycle's.
    for got, want in ((new.center, ref_new.center), (new.sigma, ref_new.sigma)):
        assert isinstance(got, np.ndarray) and got.dtype == np.float32
    np.testing.assert_allclose(new.center, ref_new.center, rtol=0, atol=1e-4)   # the command
    assert new.sigma == ref_new.sigma                          # the constant rule's sigma0
    # States of size <= ~2 (m, rad, m/s): a few ulps of 2 (2.4e-7 each).
    np.testing.assert_allclose(info.forecast_mean, ref.forecast_mean, rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(info.forecast_pos), ref.forecast_pos, rtol=0, atol=1e-6)
    # Entries are squares of spreads in units of rho: an ulp of the states (2e-7 m) over
    # rho = 1e-3 perturbs each whitened entry by 2e-4 of a spread of order 1..100, i.e. up to
    # 1e-4 relative to the largest entry.
    np.testing.assert_allclose(info.spread_gram, ref.spread_gram, rtol=0,
                               atol=1e-4 * np.abs(ref.spread_gram).max())
    # A raw uint32 key holds the same bits as the typed one: the same cycle. Another key is
    # another cycle (the key's data, read once per key object, is not kept from the last one).
    np.testing.assert_array_equal(ctl.step(st, qpos, qvel, goal, jax.random.PRNGKey(11), 7)[0],
                                  ctrl)
    other = ctl.step(st, qpos, qvel, goal, jax.random.key(12), 7)[0]
    ref_other = pure(st, qpos, qvel, goal, jax.random.fold_in(jax.random.key(12), 7))[0]
    np.testing.assert_allclose(other, ref_other, rtol=0, atol=1e-4)
    # Another key draws another prior (spread 0.01 N a rotor): far more than the 1e-4 N above.
    assert np.abs(other - ctrl).max() > 1e-3
    # The returned state feeds the next cycle as it is.
    again = ctl.step(new, qpos, qvel, goal, key, 8)
    ref_again = pure(new, qpos, qvel, goal, jax.random.fold_in(key, 8))
    np.testing.assert_allclose(again[0], ref_again[0], rtol=0, atol=1e-4)
    assert np.abs(ctl.step(st, qpos, qvel, goal, key, 8)[0] - ctrl).max() > 1e-3
    with pytest.raises(ValueError, match="cycle index"):
        ctl.step(st, qpos, qvel, goal, key, C.MAX_CYCLE_INDEX)
    # The call split for benchmarks (prepare -> compiled function -> finish) is the call: the
    # same compiled program on the same bits, so bit for bit; the input vector may already be
    # on the device.
    fn, u, finish = ctl._cycle.prepare(st, qpos, qvel, goal, key, 7)
    assert u.dtype == np.uint32 and u.ndim == 1
    for arg in (u, jax.device_put(u)):
        split_ctrl, split_new, split_info = finish(fn(arg))
        np.testing.assert_array_equal(split_ctrl, ctrl)
        np.testing.assert_array_equal(split_new.center, new.center)
        np.testing.assert_array_equal(split_info.spread_gram, info.spread_gram)


def test_the_diagnostic_is_solved_when_read_not_in_the_call(vehicle, monkeypatch):
    """The command does not wait for the gain-health eigenvalue solve: ``step`` returns without
    it, and ``info.weakest_singular`` solves ``spread_gram`` each time it is read."""
    calls = []
    solve = cycle_call.weakest_singular
    monkeypatch.setattr(cycle_call, "weakest_singular",
                        lambda g, k: calls.append(k) or solve(g, k))
    spec = ForecastSpec(control_period=0.25, periods=4, max_dt=0.125)   # shares the compile above
    ctl = EMPC(vehicle, spec, C.EMPCParams(ensemble=16))
    qpos, qvel = state_to_free_joint(X0)
    _, _, info = ctl.step(ctl.init(), qpos, qvel, np.zeros(12), jax.random.key(0))
    assert calls == [] and info.directions == vehicle.perturbation.shape[1]
    assert info.weakest_singular == solve(info.spread_gram, info.directions)
    assert calls == [info.directions]
    assert info._replace(directions=None).weakest_singular is None


def test_pinned_result_transfer_gives_the_same_cycle(vehicle, monkeypatch):
    """The cycle's result written to pinned host memory (``RuntimeOptions(host_transfers=
    "pinned")``, what "auto" picks on a GPU; the CPU backend runs it too) gives exactly what
    the plain transfer gives: the same command, spreads, Gram matrix and state, and the
    forecast's positions stay on the device; its input, through one pinned array rewritten each
    call, is each cycle's own. Bit for bit, because only where the input and result live
    differs: the cycle's computation is the same HLO on the same backend and XLA options, and
    the result's bytes are copied, not converted. "auto" is the plain transfer on the CPU."""
    params = C.EMPCParams(ensemble=16)
    spec = ForecastSpec(control_period=0.25, periods=4, max_dt=0.125)   # shares the compile above
    qpos, qvel = state_to_free_joint(X0)
    goal = np.zeros(12)
    goal[:3] = X0[:3] + 1.0
    out, placed = {}, []
    real_jit = cycle_call.jit

    def recording_jit(fn, options, **kwargs):          # where jit_cycle puts the cycle's result
        placed.append(kwargs.get("out_shardings"))
        return real_jit(fn, options, **kwargs)
    monkeypatch.setattr(cycle_call, "jit", recording_jit)
    runs = {}
    # (the pinned result read through np.asarray instead: test_read_host_..., one compile less)
    kinds = {"pageable": RuntimeOptions(host_transfers="pageable"),
             "pinned": RuntimeOptions(host_transfers="pinned")}
    for kind, options in kinds.items():
        ctl = EMPC(vehicle, spec, params, options)
        out[kind] = ctl.step(ctl.init(), qpos, qvel, goal, jax.random.key(3), 2)
        # Later cycles with other inputs: the pinned input array, rewritten in place each call
        # (cycle_call.PinnedSlot), carries each cycle's own input.
        state, runs[kind] = out[kind][1], []
        for i in range(3):
            ctrl, state, info = ctl.step(state, qpos + 0.01 * i, qvel, goal, jax.random.key(3), i)
            runs[kind].append((ctrl, state.center, info.spread_gram))
        # the split call takes its input vector as NumPy or as a JAX array, through the slot too
        fn, u, finish = ctl._cycle.prepare(state, qpos, qvel, goal, jax.random.key(3), 5)
        runs[kind].append((finish(fn(u))[0], finish(fn(jax.device_put(u)))[0]))
    assert cycle_call.pinned_host(kinds["pinned"]).memory_kind == "pinned_host"
    # The pinned cycles were compiled here (their cache keys differ) with the result in pinned
    # host memory and the forecast's positions in device memory.
    memory = [tuple(s.memory_kind for s in shard) for shard in placed if shard is not None]
    assert memory == [("pinned_host", "device")]
    (c0, s0, i0), (c1, s1, i1) = out["pageable"], out["pinned"]
    np.testing.assert_array_equal(c1, c0)
    np.testing.assert_array_equal(i1.posterior_std, i0.posterior_std)
    np.testing.assert_array_equal(i1.spread_gram, i0.spread_gram)
    assert i1.forecast_pos.sharding.memory_kind == i0.forecast_pos.sharding.memory_kind == "device"
    np.testing.assert_array_equal(np.asarray(i1.forecast_pos), np.asarray(i0.forecast_pos))
    np.testing.assert_array_equal(s1.center, s0.center)
    for got, want in zip(runs["pinned"], runs["pageable"]):
        for g, w in zip(got, want):
            np.testing.assert_array_equal(g, w)
    np.testing.assert_array_equal(*runs["pinned"][-1])
    assert not np.array_equal(runs["pinned"][0][0], runs["pinned"][2][0])
    auto = RuntimeOptions()
    assert auto.transfers() == "pageable" and cycle_call.pinned_host(auto) is None
    for bad in ({"host_transfers": "zero-copy"}, {"result_wait": "spin"},
                {"pinned_read": "mmap"}):
        with pytest.raises(ValueError, match=f"RuntimeOptions.{next(iter(bad))}"):
            RuntimeOptions(**bad)


def test_read_host_copies_pinned_results_from_their_buffer_and_polls_off_the_cpu(monkeypatch):
    """``cycle_call.read_host``: with ``pinned_read = "buffer"`` a pinned result is copied from
    its buffer (a writeable copy; ``np.asarray`` gives a read-only view), a device result still
    goes through ``np.asarray``; ``result_wait = "poll"`` waits off the CPU backend (faked
    here) and gives the same values. Both are the defaults (measured faster on a GPU)."""
    defaults = RuntimeOptions()
    assert (defaults.pinned_read, defaults.result_wait) == ("buffer", "poll")
    pinned_opts = RuntimeOptions(host_transfers="pinned")
    values = np.arange(6, dtype=np.float32)
    pinned = jax.device_put(values, cycle_call.pinned_host(pinned_opts))
    on_device = jax.device_put(values,
                               cycle_call.pinned_host(pinned_opts).with_memory_kind("device"))
    as_array = RuntimeOptions(host_transfers="pinned", pinned_read="asarray")
    assert not cycle_call.read_host(pinned, as_array).flags.writeable
    copied = cycle_call.read_host(pinned, pinned_opts)
    np.testing.assert_array_equal(copied, values)
    assert copied.flags.writeable
    assert not cycle_call.read_host(on_device, pinned_opts).flags.writeable
    assert cycle_call.result_reading(pinned_opts) == ("block", "buffer")   # the CPU: no poll
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert cycle_call.result_reading(pinned_opts) == ("poll", "buffer")
    np.testing.assert_array_equal(
        cycle_call.read_host(jax.jit(lambda v: 2 * v)(pinned), pinned_opts), 2 * values)
    assert cycle_call.result_reading(RuntimeOptions(host_transfers="pageable")) == \
        ("poll", "asarray")                                      # nothing pinned to read from


def test_pinned_slot_carries_each_write_to_the_program():
    """``cycle_call.PinnedSlot``: a program declared to read pinned memory sees each write to
    the one reused array; a vector of another size is refused."""
    pinned = cycle_call.pinned_host(RuntimeOptions(host_transfers="pinned"))
    double = jax.jit(lambda w: 2 * jax.device_put(w, pinned.with_memory_kind("device")),
                     in_shardings=pinned)
    slot = cycle_call.PinnedSlot(5, np.uint32, pinned)
    first = np.asarray(double(slot.write(np.arange(5, dtype=np.uint32))))
    np.testing.assert_array_equal(first, 2 * np.arange(5))
    second = double(slot.write(np.arange(10, 15, dtype=np.uint32)))
    np.testing.assert_array_equal(np.asarray(second), 2 * np.arange(10, 15))
    with pytest.raises(ValueError, match="slot holds 20 bytes"):
        slot.write(np.arange(6, dtype=np.uint32))


def test_auto_transfers_do_not_pin_under_the_vmm_allocator(monkeypatch):
    """XLA's VMM allocator (asked for, or forced by a command-buffer update mode) crashed the
    pinned cycle on a GPU: "auto" resolves to the plain transfer there, to pinned elsewhere."""
    assert not runtime.vmm_allocator({})
    assert not runtime.vmm_allocator({"XLA_FLAGS": "--xla_gpu_enable_command_buffer="})
    assert runtime.vmm_allocator({"XLA_PYTHON_CLIENT_ALLOCATOR": " VMM "})
    assert runtime.vmm_allocator(
        {"XLA_FLAGS": "--xla_gpu_graph_min_graph_size=1 "
                      "--xla_gpu_command_buffer_update_mode=SKIP_TEMP"})
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    monkeypatch.delenv("XLA_PYTHON_CLIENT_ALLOCATOR", raising=False)
    monkeypatch.setenv("XLA_FLAGS", "")
    assert RuntimeOptions().transfers() == "pinned"
    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_command_buffer_update_mode=SKIP_TEMP")
    assert RuntimeOptions().transfers() == "pageable"
    assert RuntimeOptions(host_transfers="pinned").transfers() == "pinned"   # asked for: kept


@pytest.mark.parametrize("knots", [1, 2])
def test_gauss_newton_iterations_keep_the_first_update_on_a_linear_forecast(vehicle, knots):
    """On the stand-in forecast, linear in the commands, and with no command at its bound
    (where clipping makes the problem nonlinear), the first update is already the minimiser of
    J, so two more Gauss-Newton steps (``iterations`` 3: the prior moved to the
    posterior mean, forecast again, carried back by ``update.relinearised_outcomes``) leave
    the command and the next first guess where they were, to round-off. Each step's outcomes
    equal the prior's own to a few float32 ulps of 1.5 m positions, which the update magnifies
    ~200x into the command (``test_cycle_folds_the_index_in_and_returns_host_values``): ~1e-4 N
    a step, bound 3e-4 N for two (measured 2.7e-5 N with one knot, 8.9e-5 N with two)."""
    spec = ForecastSpec(control_period=0.25, periods=4, max_dt=0.125)
    qpos, qvel = state_to_free_joint(X0)
    goal = np.r_[1.0, 1.0, 1.0, np.zeros(9)]
    out = []
    for iterations in (1, 3):
        ctl = EMPC(vehicle, spec, C.EMPCParams(ensemble=64, iterations=iterations, knots=knots))
        ctrl, state, _ = ctl.step(ctl.init(), qpos, qvel, goal, jax.random.key(5))
        out.append((ctrl, np.asarray(state.center)))
    (ctrl1, center1), (ctrl3, center3) = out
    assert np.abs(ctrl1 - vehicle.trim).max() > 0.5           # a correction worth the name
    assert np.all(ctrl1 > vehicle.ctrl_lo + 0.1) and np.all(ctrl1 < vehicle.ctrl_hi - 0.1)
    np.testing.assert_allclose(ctrl3, ctrl1, rtol=0, atol=3e-4)
    np.testing.assert_allclose(center3, center1, rtol=0, atol=3e-4)


class CurvedEMPC(C.EMPC):
    """EMPC on the stand-in forecast with each command's offset from hover bent,
    d -> d + d |d| / 2: the update's linear extrapolation no longer lands on J's minimum."""

    def _shared(self):
        sh = super()._shared()
        linear = linear_forecast(self.vehicle, self.spec)
        trim = jnp.asarray(self.vehicle.trim, jnp.float32)

        def forecast(qpos, qvel, U, phys=None):
            d = U - trim
            return linear(qpos, qvel, trim + d + 0.5 * d * jnp.abs(d), phys)
        return dataclasses.replace(sh, forecast=forecast)


def test_gauss_newton_iterations_converge_on_a_curved_forecast(vehicle):
    """Where the forecast bends, the steps move the command (the first update's extrapolation
    misses the minimum: ~1 N on one rotor, measured 1.03 N) and settle on a fixed point: the
    fifth step moves it by less than a twentieth of what the first two did (measured 5e-3 N
    against 1.03 N)."""
    spec = ForecastSpec(control_period=0.25, periods=4, max_dt=0.125)
    qpos, qvel = state_to_free_joint(X0)
    goal = np.r_[1.0, 1.0, 1.0, np.zeros(9)]
    ctrl = {}
    for iterations in (1, 3, 5):
        ctl = CurvedEMPC(vehicle, spec, C.EMPCParams(ensemble=64, iterations=iterations))
        ctrl[iterations] = ctl.step(ctl.init(), qpos, qvel, goal, jax.random.key(5))[0]
    first = np.abs(ctrl[3] - ctrl[1]).max()
    assert first > 0.3, ctrl
    assert np.abs(ctrl[5] - ctrl[3]).max() < first / 20, ctrl


@pytest.mark.parametrize("knots", [1, 2])
def test_exact_sampling_takes_the_draw_out_of_the_command(vehicle, knots):
    """On the stand-in forecast, linear in the commands and away from the bounds, the posterior
    mean is the Kalman step of the prior's covariance; with ``sampling`` exact that covariance
    is the prior's own whatever the draw, so two keys give one command (``selection`` mean), to
    the ~1e-4 N a cycle's float32 round-off makes of it (bound 3e-4 N, as the iterations' test
    argues). Random draws of 64 members over 4 K directions leave the sample covariance
    ~sqrt(4 K / 64) off, and the two keys' commands apart by far more than that (measured: exact
    2.3e-5 / 2.2e-5 N, random 0.12 / 0.53 N, for one and two knots)."""
    spec = ForecastSpec(control_period=0.25, periods=4, max_dt=0.125)
    qpos, qvel = state_to_free_joint(X0)
    goal = np.r_[1.0, 1.0, 1.0, np.zeros(9)]
    spread = {}
    for sampling in ("random", "exact"):
        ctl = EMPC(vehicle, spec, C.EMPCParams(ensemble=64, sampling=sampling, selection="mean",
                                               knots=knots))
        a, b = (ctl.step(ctl.init(), qpos, qvel, goal, jax.random.key(k))[0] for k in (5, 6))
        assert np.all(a > vehicle.ctrl_lo + 0.1) and np.all(a < vehicle.ctrl_hi - 0.1)
        spread[sampling] = np.abs(a - b).max()
    assert spread["exact"] < 3e-4
    assert spread["random"] > 30 * 3e-4
