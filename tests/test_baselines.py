"""The sampling baselines (empc_mj.baselines): closed loop on a shortened climb, the MPPI -> argmin
identity, option validation, CycleInfo contents and the shared compile cache.

Closed-loop check, per baseline at its defaults: the climb of Experiment 1 cut to 15 s at
E = 64 (at EMPC's own first-guess spread no sampling baseline makes the manoeuvre:
docs/compare.md). The mean position error over the successive 2.5 s windows [0, 2.5),
[2.5, 5), ..., [12.5, 15) must decrease strictly over the approach (the first four windows,
1.5 m -> 0.1-0.3 m) and never rise by more than 0.05 m (the settle radius) after it: near the
goal a sampler may jitter at the centimetre level (MPPI's and PS's annealed passes, seeds 0-3,
fall in every window, to 0.03-0.10 m). The error at 15 s must be below 0.3 m (MPPI and PS,
seeds 0-3: 0.03-0.07 m).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from empc_mj.baselines import common
from empc_mj.baselines.cem import CEM
from empc_mj.baselines.mppi import MPPI, MPPIParams, mppi_weights, weighted_command
from empc_mj.baselines.ps import PredictiveSampling, PSParams, best_member
from empc_mj.controllers import CONTROLLERS, build_controller, check_options
from empc_mj.errors import UserError
from empc_mj.forecast import ForecastSpec
from empc_mj.model import PACKAGE_MODELS, analyse
from empc_mj.scenarios import default_config
from empc_mj.simulate import simulate

from standin import with_linear_forecast

E_TEST = 64
DURATION = 15.0
WINDOW = 2.5
FINAL_TOL_M = 0.3
RISE_TOL_M = 0.05
TUNED = {"mppi": {}, "ps": {}, "cem": {}}   # the closed-loop check's options: the defaults


def climb(controller, options=None, **kw):
    kw = {"duration": DURATION, "ensemble": E_TEST, "record": False, "figures": False, **kw}
    return default_config("climb").replace(controller=controller,
                                           controller_options=dict(options or {}), **kw)


@pytest.fixture(scope="module", params=sorted(TUNED))
def climb_run(request):
    name = request.param
    return name, simulate(climb(name, TUNED[name]))


def test_baseline_climbs_toward_the_goal(climb_run):
    name, r = climb_run
    tr = r.trajectory
    assert r.status == "ok", r.message
    err = np.linalg.norm(tr.state[:, :3] - tr.goal[:, :3], axis=1)
    n = int(round(WINDOW / r.config.control_period))
    windows = err[: len(err) // n * n].reshape(-1, n).mean(axis=1)
    assert len(windows) == int(DURATION / WINDOW)
    assert np.all(np.diff(windows[:4]) < 0), (name, windows)
    assert np.all(np.diff(windows) <= RISE_TOL_M), (name, windows)
    assert err[-1] < FINAL_TOL_M, (name, err[-1])
    assert np.all(np.isfinite(tr.ctrl)) and np.all(tr.ctrl >= 0) and np.all(tr.ctrl <= 12)


def test_cycle_info_is_filled(climb_run):
    name, r = climb_run
    tr = r.trajectory
    assert np.all(np.isfinite(tr.weakest_singular)) and np.all(tr.weakest_singular > 0)
    assert np.all(np.isfinite(tr.ctrl_std)) and np.all(tr.ctrl_std >= 0)
    np.testing.assert_allclose(tr.prior_sigma, 0.01, rtol=1e-6)   # the constant spread rule


def test_mppi_weights_tend_to_argmin():
    """lambda -> 0: the MPPI weights are one-hot on argmin J, the weighted command is the best
    member, exactly predictive sampling's choice; lambda -> inf: the plain mean.

    Exactly: at lambda = 1e-30 every exp(-(J - min J) / lambda) but the best's underflows to
    0 and the best's is exp(0) = 1, so w @ U sums 1 * u_best and zeros, with no rounding."""
    rng = np.random.default_rng(0)
    U = jnp.asarray(4.9 + 0.1 * rng.standard_normal((50, 4)), jnp.float32)
    J = jnp.asarray(rng.uniform(1e2, 1e6, 50), jnp.float32)
    for kw in ({"temperature": 1e-30}, {"relative_temperature": 1e-30}):
        w = mppi_weights(J, **kw)
        assert int(jnp.argmax(w)) == int(jnp.argmin(J)) and float(w.max()) == 1.0
        u, std = weighted_command(U, w)
        np.testing.assert_array_equal(np.asarray(u), np.asarray(best_member(U, J)))
        np.testing.assert_array_equal(np.asarray(std), 0.0)
    w = mppi_weights(J, temperature=1e30)
    # every weight exp(-1e-24) = 1, normalised to 1/50: both sides are float32 sums of 50 terms,
    # ~log2(50) = 6 roundings of eps/2 (6e-8) each: 4e-7 relative apart at most
    np.testing.assert_allclose(np.asarray(weighted_command(U, w)[0]), np.asarray(U.mean(0)),
                               rtol=1e-6)
    # non-finite costs never get weight; relative temperature is scale-free
    Jn = J.at[3].set(jnp.inf).at[7].set(jnp.nan)
    w = mppi_weights(Jn, relative_temperature=0.1)
    assert float(w[3]) == 0.0 and float(w[7]) == 0.0 and abs(float(w.sum()) - 1) < 1e-6
    # The exponent x = (J - min J) / (0.001 range) is <= 1000, computed to a few eps (3e-7)
    # relative on either scale: weight exp(-x) is then x * 3e-7 relative apart, within 1e-5 up to
    # x = 33, and beyond that below exp(-33) = 5e-15, inside atol.
    np.testing.assert_allclose(np.asarray(mppi_weights(1e3 * J)), np.asarray(mppi_weights(J)),
                               rtol=1e-5, atol=1e-7)


def test_mppi_at_zero_temperature_is_predictive_sampling(vehicle):
    """Whole cycle: MPPI with the nominal among its members and lambda = 1e-30 applies the same
    command as predictive sampling from the same key (same draw, same forecast, same J). What
    differs is the choice from the costs alone, so both plan on the stand-in forecast
    (``standin.py``), at a fraction of the MJX forecast's compile.

    Two compilations of different cycles: XLA may order the draw's 4 x 4 product or the
    forecast's sums differently, an ulp of the ~4.9 N commands (4.8e-7 N) apart, so within
    1e-6 N (2 ulps) rather than bit for bit; the positions, near 0 m after a 1 s forecast, move
    far less than 1e-6 m from such a command difference."""
    goal = np.asarray(default_config("climb").waypoints[0])
    spec = ForecastSpec(0.25, 4, 0.125)
    mppi = with_linear_forecast(MPPI)(vehicle, spec, MPPIParams(
        ensemble=E_TEST, temperature=1e-30, include_nominal=True, noise_scale=30.0))
    ps = with_linear_forecast(PredictiveSampling)(vehicle, spec,
                                                  PSParams(ensemble=E_TEST, noise_scale=30.0))
    qpos, qvel = np.zeros(vehicle.model.nq), np.zeros(vehicle.model.nv)
    qpos[vehicle.qpos_adr + 3] = 1.0
    sm, sp = mppi.init(), ps.init()
    for k in range(3):
        key = jax.random.fold_in(jax.random.key(7), k)
        um, sm, im = mppi.step(sm, qpos, qvel, goal, key)
        up, sp, ip = ps.step(sp, qpos, qvel, goal, key)
        np.testing.assert_allclose(um, up, rtol=0, atol=1e-6)
        np.testing.assert_allclose(np.asarray(im.forecast_pos), np.asarray(ip.forecast_pos),
                                   atol=1e-6)
        assert float(im.weakest_singular) == pytest.approx(float(ip.weakest_singular), rel=1e-5)
        assert np.abs(um - vehicle.trim).max() > 0     # it did move off the trim


@pytest.mark.parametrize("model", ["quadrotor.xml", "hexarotor.xml"])
def test_objective_prior_term_is_half_eps_squared(model):
    """J's prior term in command space, via the pseudo-inverse of P, equals 1/2 ||eps||^2 for an
    unclipped draw u = u_bar + sigma P eps, on the quadrotor and on the hexarotor, whose
    C_uu = sigma^2 P P^T (6 x 6, rank 4) is singular: P^+ P = I_4."""
    vehicle = analyse(PACKAGE_MODELS / model)
    assert np.linalg.matrix_rank(vehicle.perturbation) == 4
    P = jnp.asarray(vehicle.perturbation, jnp.float32)
    P_pinv = jnp.asarray(np.linalg.pinv(vehicle.perturbation), jnp.float32)
    eps = jax.random.normal(jax.random.key(1), (8, P.shape[1]))
    center, sigma = jnp.asarray(vehicle.trim, jnp.float32), 0.01
    U = center + sigma * eps @ P.T
    goal = jnp.zeros(12)
    Z = jnp.zeros((8, 12))
    J = common.objective(U, Z, goal, jnp.full(12, 1e-3), center, sigma, P_pinv)
    # float32: u carries ~2e-7 round-off, i.e. ~1e-5 / sigma in eps
    np.testing.assert_allclose(np.asarray(J), 0.5 * np.sum(np.asarray(eps) ** 2, axis=1),
                               rtol=1e-2, atol=1e-2)
    # angle errors are wrapped: a yaw of 2 pi - 1e-3 is 1e-3 from 0
    Z = Z.at[:, 5].set(2 * np.pi - 1e-3)
    J2 = common.objective(U, Z, goal, jnp.full(12, 1e-3), center, sigma, P_pinv)
    np.testing.assert_allclose(np.asarray(J2 - J), 0.5, rtol=2e-2)


@pytest.mark.parametrize("knots", [1, 2])
def test_grouped_noise_scales_draw_each_group_at_its_own_spread(knots):
    """``noise_scale`` as a list: member e is drawn at scale ``floor(e L / E)`` of the list, the
    groups' sizes differ by at most one, and each group's sample std is its scale times sigma.
    With 250 members a group (x 4 basis columns x knots), the std's sampling error is
    ~1/sqrt(2 n) < 3 %: the bound is 10 %."""
    np.testing.assert_array_equal(common.member_scales([1, 10, 30], 7), [1, 1, 1, 10, 10, 30, 30])
    np.testing.assert_array_equal(common.member_scales(3.0, 4), [3, 3, 3, 3])
    P = jnp.eye(4)
    center = jnp.full((knots, 4) if knots > 1 else (4,), 5.0)
    U = common.sample_ensemble(jax.random.key(0), center, 0.01, P, 1000, 0.0, 12.0,
                               nominal=False, noise_scale=(1.0, 4.0, 16.0, 64.0))
    assert U.shape == (1000, *center.shape)
    spread = np.asarray(U - center).reshape(4, 250, -1).std(axis=(1, 2))
    np.testing.assert_allclose(spread, 0.01 * np.array([1, 4, 16, 64]), rtol=0.1)
    # one scale as a list is the scalar draw, bit for bit
    one = common.sample_ensemble(jax.random.key(1), center, 0.01, P, 8, 0.0, 12.0, False, 3.0)
    listed = common.sample_ensemble(jax.random.key(1), center, 0.01, P, 8, 0.0, 12.0, False,
                                    (3.0,))
    np.testing.assert_array_equal(np.asarray(one), np.asarray(listed))


def test_registry_and_budget():
    from empc_mj.baselines.cem import CEMParams
    assert {"empc", "mppi", "ps", "cem"} <= set(CONTROLLERS)
    for E, iters in ((100, 2), (100, 3), (64, 4), (7, 3)):
        p = CEMParams(ensemble=E, iterations=iters)
        assert sum(p.sizes) == E and max(p.sizes) - min(p.sizes) <= iters
    assert CEMParams(ensemble=100).sizes == (50, 50) and CEMParams().elites(50) == 5
    assert CEMParams().elites(16) == 2                     # never fewer than 2 elites


@pytest.mark.parametrize("controller, options, needle", [
    ("mppi", {"temp": 1.0}, "unknown controller_options for mppi: temp"),
    ("mppi", {"temperature": -1.0}, "mppi.temperature must be a positive number"),
    ("mppi", {"relative_temperature": "hot"}, "mppi.relative_temperature must be a positive"),
    ("mppi", {"include_nominal": 1}, "mppi.include_nominal must be true or false"),
    ("ps", {"noise_scale": 0}, "ps.noise_scale must be a positive number"),
    ("ps", {"noise_scale": []}, "ps.noise_scale must be a positive number or a non-empty list"),
    ("mppi", {"noise_scale": [1, -3]}, "mppi.noise_scale must be a positive number or a"),
    ("ps", {"temperature": 1.0}, "unknown controller_options for ps: temperature"),
    ("ps", {"iterations": 0}, "ps.iterations must be an integer >= 1"),
    ("mppi", {"iterations": 40}, "leaves fewer than 2 of the 64 members per pass"),
    ("ps", {"anneal": 0}, "ps.anneal must be a positive number"),
    ("cem", {"iterations": 0}, "cem.iterations must be an integer >= 1"),
    ("cem", {"iterations": 2.5}, "cem.iterations must be an integer >= 1"),
    ("cem", {"elite_fraction": 1.5}, "cem.elite_fraction must be a number in (0, 1]"),
    ("cem", {"iterations": 40}, "leaves fewer than 2 of the 64 members"),
    ("mppi", {"knots": 3}, "mppi.knots must divide horizon_steps (4)"),
    ("ps", {"knots": 0}, "ps.knots must be an integer >= 1"),
    ("cem", {"cost": "stage"}, "cem.cost must be one of terminal, running"),
    ("empc", {"temperature": 1.0}, "unknown controller_options for empc: temperature"),
    ("empc", {"selection": "mode"}, "empc.selection must be one of median, mean"),
    ("empc", {"svd_rtol": 1.0}, "empc.svd_rtol must be in [0, 1)"),
    ("empc", {"rho_basis": "rotated"}, "empc.rho_basis must be one of variables, authors"),
    ("empc", {"rho_basis": "authors", "update_method": "gram"}, "needs update_method svd"),
    ("empc", {"iterations": 0}, "empc.iterations must be an integer >= 1"),
    ("empc", {"iterations": 1.5}, "empc.iterations must be an integer >= 1"),
    ("empc", {"sampling": "sobol"}, "empc.sampling must be one of random, exact"),
])
def test_bad_options(controller, options, needle):
    with pytest.raises(UserError, match=None) as exc:
        check_options(climb(controller, options))
    assert needle in str(exc.value) and "\n" not in str(exc.value)


def test_exact_sampling_needs_more_members_than_directions():
    """4 knots of the 4 perturbed directions are 16: E = 17 is the least that samples them
    exactly, E = 16 is one line."""
    check_options(climb("empc", {"sampling": "exact"}, ensemble=17, control_knots=4))
    with pytest.raises(UserError) as exc:
        check_options(climb("empc", {"sampling": "exact"}, ensemble=16, control_knots=4))
    assert "(4 knots x 4 = 16), got ensemble 16" in str(exc.value)
    assert "\n" not in str(exc.value)


def test_bad_options_from_the_cli(capsys, tmp_path):
    from empc_mj.cli import main
    assert main(["run", "climb", "--controller", "mppi", "--set",
                 'controller_options={"lambda": 1}', "--out", str(tmp_path / "x"), "-q"]) == 2
    err = capsys.readouterr().err
    assert "unknown controller_options for mppi: lambda" in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_compiled_once_per_configuration(vehicle):
    """Two controllers of one configuration share one compiled cycle; the seed is not part of
    the configuration."""
    cfg = climb("ps", TUNED["ps"])
    a = build_controller(cfg, vehicle)
    b = build_controller(cfg.replace(seed=5), vehicle)
    assert a._cycle is b._cycle
    qpos, qvel = np.zeros(vehicle.model.nq), np.zeros(vehicle.model.nv)
    qpos[vehicle.qpos_adr + 3] = 1.0
    goal = np.asarray(cfg.waypoints[0])
    s = a.init()
    for k in range(3):
        _, s, _ = a.step(s, qpos, qvel, goal, jax.random.key(k))
    _, _, _ = b.step(b.init(), qpos, qvel, goal, jax.random.key(9))
    assert [fn._cache_size() for fn in a.compiled()] == [1]      # JAX's own cache: one compile


def test_running_cost_sums_the_terminal_cost_over_the_periods(rng):
    """``cost = "running"``: J over every period's forecast is the sum of the terminal J of
    each period, the prior term counted once (float32 sums of O(1e4) terms: 1e-5 relative)."""
    E, N, nu = 6, 4, 4
    P = rng.standard_normal((nu, 4))
    U = jnp.asarray(5 + rng.standard_normal((E, 2, nu)), jnp.float32)       # two knots
    center = jnp.asarray(5 + rng.standard_normal((2, nu)), jnp.float32)
    Z = jnp.asarray(rng.standard_normal((E, N, 12)), jnp.float32)
    goal, rho, sigma = jnp.zeros(12), jnp.full(12, 0.1), jnp.float32(0.5)
    P_pinv = jnp.asarray(np.linalg.pinv(P), jnp.float32)
    running = common.objective(U, Z, goal, rho, center, sigma, P_pinv)
    each = [common.objective(U, Z[:, n], goal, rho, center, sigma, P_pinv) for n in range(N)]
    prior = common.objective(U, jnp.broadcast_to(goal, (E, 12)), goal, rho, center, sigma,
                             P_pinv)
    np.testing.assert_allclose(running, sum(each) - (N - 1) * prior, rtol=1e-5)
    per_period = common.objective(U, Z, jnp.broadcast_to(goal, (N, 12)), rho, center, sigma,
                                  P_pinv)
    np.testing.assert_array_equal(per_period, running)


@pytest.mark.parametrize("controller", [MPPI, CEM])
def test_knotted_baseline_applies_the_first_knot_and_shifts_its_plan(vehicle, controller):
    """With 4 knots over the 4 periods the baselines plan (K, nu): the plant gets the plan's
    first knot and the next centre is the plan a period on, its last knot held. On the
    stand-in forecast (``standin.py``): this is the plan's bookkeeping, not the physics."""
    params = controller.params_type(ensemble=E_TEST, knots=4, cost="running",
                                    noise_scale=30.0)
    ctl = with_linear_forecast(controller)(vehicle, ForecastSpec(0.25, 4, 0.125), params)
    state = ctl.init()
    assert state.center.shape == (4, vehicle.nu)
    qpos, qvel = np.zeros(vehicle.model.nq), np.zeros(vehicle.model.nv)
    qpos[vehicle.qpos_adr + 3] = 1.0
    goal = np.asarray(default_config("climb").waypoints[0])
    ctrl, new, info = ctl.step(state, qpos, qvel, goal, jax.random.key(0))
    assert ctrl.shape == (vehicle.nu,) and new.center.shape == (4, vehicle.nu)
    assert np.all(np.isfinite(ctrl)) and np.abs(ctrl - vehicle.trim).max() > 0
    # the shifted plan: knots 1..3 of the plan, then the last again; knot 0 was applied
    np.testing.assert_array_equal(new.center[2], new.center[3])
    ctrl2, _, _ = ctl.step(new, qpos, qvel, goal, jax.random.key(1))
    assert np.all(np.isfinite(ctrl2)) and info.posterior_std.shape == (vehicle.nu,)
    # 2 knots of two periods each: a period on, the first new knot averages the applied knot
    # and the second (float32 sums of ~5 N: 1e-6 N), and the second is held
    two = with_linear_forecast(controller)(vehicle, ForecastSpec(0.25, 4, 0.125),
                                           controller.params_type(ensemble=E_TEST, knots=2,
                                                                  cost="running",
                                                                  noise_scale=30.0))
    ctrl, new, _ = two.step(two.init(), qpos, qvel, goal, jax.random.key(0))
    np.testing.assert_allclose(new.center[0], (ctrl + new.center[1]) / 2, rtol=0, atol=1e-6)


def test_objective_trajectory_and_knots_are_the_sampling_controllers():
    """The sampling baselines take a goal per period and knots; NMPC takes the goal per period
    and plans one command per period, so it takes knots only as one per period (figure8's 8
    of 8) and refuses others in one line."""
    for name in ("mppi", "ps", "cem", "nmpc"):
        check_options(default_config("figure8").replace(controller=name))
    with pytest.raises(UserError, match="plans one command per period") as exc:
        check_options(default_config("figure8").replace(controller="nmpc", control_knots=4))
    assert "\n" not in str(exc.value)


def test_cem_takes_two_knots_where_they_fit_the_horizon():
    """CEM's config default is two warm-started knots where two segments of whole forecast
    steps fit the horizon; one held command where they do not (one RK6 step over the horizon);
    the config's control_knots where set. MPPI and PS keep the held command."""
    from empc_mj.baselines.cem import CEMParams
    climb = default_config("climb").replace(controller="cem")
    assert CEMParams.from_config(climb).knots == 2
    one_step = climb.replace(forecast_integrator="rk6", forecast_max_dt=1.0)
    assert CEMParams.from_config(one_step).knots == 1
    assert CEMParams.from_config(default_config("figure8").replace(controller="cem")).knots == 8
    assert PSParams.from_config(climb.replace(controller="ps")).knots == 1
    assert MPPIParams.from_config(climb.replace(controller="mppi")).knots == 1


def test_refining_passes_search_around_the_last_plan_at_the_annealed_spread(vehicle):
    """``iterations`` = 3, ``anneal`` = 0.2 (``common.sampling_cycle``) on the stand-in
    forecast, from hover with goals 5 cm and 20 cm above (``standin.py``: the search's
    bookkeeping, not the physics), keys 0-3.

    * Predictive sampling keeps the last plan as each pass's member 0, so the applied command's
      J is never above the best of the first pass, reproduced alone from its own key (the first
      of three split keys, 22 of the 64 members at 20 sigma): within 1e-5 relative, the float32
      round-off of J's O(1e4) summed in batches of different sizes. 20 cm away the first pass
      does beat the nominal (hover), so that bound is not the nominal's.
    * The later passes refine what 20 sigma cannot: 5 cm away no draw of the first pass beats
      hovering, and the refined command's J is below 0.85 of it (0.74-0.75 over the keys).
    * The last pass draws at 20 x 0.2^2 = 0.8 sigma: the spread of its members is 0.04 times
      that of one pass at 20 sigma, within a factor 2 either way (a std from 21 and 64 draws:
      about 18 % apart one sigma)."""
    spec = ForecastSpec(0.25, 4, 0.125)
    Linearised = with_linear_forecast(PredictiveSampling)
    refined = Linearised(vehicle, spec, PSParams(ensemble=E_TEST, noise_scale=20.0,
                                                 iterations=3, anneal=0.2))
    assert refined.params.sizes == (22, 21, 21)
    first = Linearised(vehicle, spec, PSParams(ensemble=22, noise_scale=20.0, iterations=1))
    whole = Linearised(vehicle, spec, PSParams(ensemble=E_TEST, noise_scale=20.0,
                                               iterations=1))
    sh = refined._shared()
    qpos, qvel = np.zeros(vehicle.model.nq), np.zeros(vehicle.model.nv)
    qpos[vehicle.qpos_adr + 3] = 1.0
    state = refined.init()

    def cost(u, goal):
        Z = sh.forecast(qpos, qvel, u[None], None)[:, -1, :]
        return float(common.objective(u[None], Z, goal, sh.rho, state.center, state.sigma,
                                      sh.P_pinv)[0])

    cycles = [jax.jit(c.build_cycle(c._shared())) for c in (refined, first, whole)]
    for height in (0.05, 0.2):
        goal = np.zeros(12, np.float32)
        goal[2] = height
        J_hover = cost(jnp.asarray(vehicle.trim, jnp.float32), goal)
        for k in range(4):
            key = jax.random.key(k)
            u_refined, _, info_refined = cycles[0](state, qpos, qvel, goal, key)
            u_first, _, _ = cycles[1](state, qpos, qvel, goal, jax.random.split(key, 3)[0])
            J_refined, J_first = cost(u_refined, goal), cost(u_first, goal)
            assert J_refined <= J_first * (1 + 1e-5), (height, k, J_refined, J_first)
            if height == 0.05:
                assert J_first == J_hover and J_refined < 0.85 * J_first, (k, J_refined)
                continue
            assert J_first < J_hover, (k, J_first, J_hover)
            _, _, info_whole = cycles[2](state, qpos, qvel, goal, key)
            ratio = np.asarray(info_refined.posterior_std) / np.asarray(info_whole.posterior_std)
            assert np.all((ratio > 0.04 / 2) & (ratio < 0.04 * 2)), (k, ratio)
