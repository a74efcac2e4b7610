"""The Bayes-optimal dual controller of the scalar unknown-gain problem by DP (dualmpc.model.bayes)."""

from __future__ import annotations

import numpy as np
import pytest

from dualmpc.exceptions import InvalidTypeError, NonFiniteError, OutOfRangeError, ShapeError
from dualmpc.model.bayes import (
    DPGrid,
    ScalarGainProblem,
    cautious_input,
    ce_input,
    episode_draws,
    lqr_riccati,
    refinement_study,
    riccati_cost,
    simulate_bayes_policy,
    solve_bayes_dp,
)

# the preset (docs/bayes.md): integrator, gain prior N(0.5, 0.5), the CE input (-0.78) and the cautious one
# (-0.50) both differ from the DP's first input (about -0.9: it probes)
PRESET = ScalarGainProblem(a=1.0, sigma_w2=0.25, q=1.0, r=1.0, q_T=1.0, u_min=-2.0, u_max=2.0, T=20)
X0, MU0, S2_0 = 1.0, 0.5, 0.5


def preset_grid(n_x: int, n_mu: int, n_s2: int, n_quad: int, *, u_tol: float = 1e-6) -> DPGrid:
    return DPGrid(
        x_max=5.0, n_x=n_x, mu_min=-2.0, mu_max=3.0, n_mu=n_mu, s2_min=1e-3, s2_max=0.5, n_s2=n_s2,
        n_u=41, n_quad=n_quad, u_tol=u_tol,
    )  # fmt: skip


# the grid the MC tests use (the third of the refinement sequence: |V0 change| 0.30 from the second)
MC_GRID = (17, 41, 9, 12)
MC_GRID_ERROR = 0.30
"""|V_0(MC_GRID) - V_0(previous grid)| as measured (docs/bayes.md), taken as the grid error of V_0."""

KNOWN = ScalarGainProblem(a=1.1, sigma_w2=0.1, q=1.0, r=0.1, q_T=2.0, u_min=-50.0, u_max=50.0, T=12)


@pytest.fixture(scope="module")
def known_gain():
    # s2 tiny (gain known to 1e-5) and a box that never binds on |x| <= 5 (|k_t| < 2.3 for b = 0.5)
    grid = DPGrid(x_max=5.0, n_x=8, mu_min=0.3, mu_max=0.7, n_mu=5, s2_min=1e-11, s2_max=1e-9, n_s2=3,
                  n_u=41, n_quad=4, u_tol=1e-10)  # fmt: skip
    return solve_bayes_dp(KNOWN, grid, threads=1)


def test_riccati_limit_value_and_policy(known_gain):
    P, K = lqr_riccati(KNOWN, b=0.5)
    assert np.max(np.abs(K[:, ...] * 5.0)) < 50.0  # the box never binds
    for x0 in (1.0, -2.3, 4.0):
        want = riccati_cost(KNOWN, x0, b=0.5)
        u, j = known_gain.bellman(0, x0, 0.5, 1e-10)
        # V_t is quadratic in x with a known gain; the interpolation, extrapolation and quadrature are exact
        # for quadratics, so what is left is the u tolerance (squared) and the 1e-10 variance
        assert abs(j - want) <= 1e-6 * want
        assert abs(u - (-K[0] * x0)) <= 1e-6 * abs(K[0] * x0)
    # later stages and the interpolated table too
    for t in (3, 11):
        u = known_gain.policy(t, np.array([-1.0, 0.7]), 0.5, 1e-10)
        np.testing.assert_allclose(u, -K[t] * np.array([-1.0, 0.7]), rtol=1e-6)
    x = np.array([-4.9, 0.13, 3.3, 6.0])  # 6.0 is outside the grid: quadratic extrapolation
    want_V = P[2] * x**2 + KNOWN.sigma_w2 * np.sum(P[3:])
    np.testing.assert_allclose(known_gain.value(2, x, 0.5, 1e-10), want_V, rtol=1e-6)


def test_riccati_cost_closed_form():
    p = ScalarGainProblem(a=2.0, sigma_w2=0.5, q=1.0, r=1.0, q_T=3.0, u_min=-1.0, u_max=1.0, T=1)
    # one step: p_1 = 3, p_0 = 1 + 4 * 3 - (2 * 3)^2 / (1 + 3) = 4
    assert riccati_cost(p, 2.0, b=1.0) == pytest.approx(4.0 * 4.0 + 0.5 * 3.0, rel=1e-14)


def test_value_is_the_table_at_the_nodes_and_terminal_is_quadratic(known_gain):
    g = known_gain.grid
    X, M, S = np.meshgrid(g.x, g.mu, g.s2, indexing="ij")
    np.testing.assert_allclose(known_gain.value(4, X, M, S), known_gain.V[4], rtol=1e-13, atol=1e-13)
    x = np.linspace(-7.0, 7.0, 9)
    np.testing.assert_allclose(known_gain.value(KNOWN.T, x, 0.5, 1e-10), KNOWN.q_T * x**2, rtol=1e-12, atol=1e-12)


@pytest.fixture(scope="module")
def preset_mc():
    sol = solve_bayes_dp(PRESET, preset_grid(*MC_GRID))
    return sol


@pytest.mark.slow
def test_refinement_differences_shrink():
    grids = [preset_grid(9, 11, 4, 6), preset_grid(13, 21, 6, 8), preset_grid(*MC_GRID)]
    study = refinement_study(PRESET, grids, X0, MU0, S2_0)
    d = study.differences
    assert d.shape == (2,)
    assert d[1] < d[0], (study.V0, d)
    assert d[1] <= MC_GRID_ERROR + 0.05, (study.V0, d)  # the grid error the MC test allows
    # probing: the DP's first input is larger in magnitude than the CE one on the finest grid
    assert abs(study.u0[-1]) > abs(float(ce_input(PRESET, 0, X0, MU0))) + 0.05


@pytest.mark.slow
def test_monte_carlo_mean_matches_V0_and_beats_ce_and_cautious(preset_mc):
    sol = preset_mc
    _, V0 = sol.bellman(0, X0, MU0, S2_0)
    E = 10_000
    dp = simulate_bayes_policy(sol, X0, MU0, S2_0, E, seed=11)
    assert dp.cost.shape == (E,) and dp.x.shape == (E, PRESET.T + 1) and dp.u.shape == (E, PRESET.T)
    assert np.all(np.abs(dp.u) <= 2.0)
    # within the 95% MC interval widened by the measured grid error of V_0
    assert abs(dp.mean - float(V0)) <= 1.96 * dp.stderr + MC_GRID_ERROR, (dp.mean, dp.stderr, float(V0))

    def ce(t, x, mu, s2):
        return ce_input(PRESET, t, x, mu)

    def cautious(t, x, mu, s2):
        return cautious_input(PRESET, t, x, mu, s2)

    for ctrl in (ce, cautious):
        other = simulate_bayes_policy(sol, X0, MU0, S2_0, E, seed=11, controller=ctrl)
        np.testing.assert_array_equal(other.b, dp.b)  # paired: the same gains and noise
        diff = dp.cost - other.cost
        se = np.std(diff, ddof=1) / np.sqrt(E)
        # DP no worse than the other beyond the paired 95% interval
        assert np.mean(diff) <= 1.96 * se, (ctrl.__name__, np.mean(diff), se)


def test_episode_draws_do_not_depend_on_the_number_of_episodes():
    b3, w3 = episode_draws(5, 3, 4)
    b7, w7 = episode_draws(5, 7, 4)
    np.testing.assert_array_equal(b3, b7[:3])
    np.testing.assert_array_equal(w3, w7[:3])
    gen = np.random.default_rng(np.random.SeedSequence(5).spawn(3)[2])
    assert gen.standard_normal() == b3[2]
    np.testing.assert_array_equal(gen.standard_normal(4), w3[2])


def test_simulation_is_the_update_and_seeded(known_gain):
    s1 = simulate_bayes_policy(known_gain, 1.0, 0.5, 1e-10, 5, seed=3)
    s2 = simulate_bayes_policy(known_gain, 1.0, 0.5, 1e-10, 8, seed=3)
    np.testing.assert_array_equal(s1.cost, s2.cost[:5])
    # recompute episode 0 by hand
    xi_b, xi_w = episode_draws(3, 1, KNOWN.T)
    b = 0.5 + np.sqrt(1e-10) * xi_b[0]
    x, cost = 1.0, 0.0
    for t in range(KNOWN.T):
        u = s1.u[0, t]
        cost += x * x + 0.1 * u * u
        x = 1.1 * x + b * u + np.sqrt(0.1) * xi_w[0, t]
        assert s1.x[0, t + 1] == pytest.approx(x, rel=1e-12, abs=1e-12)
    cost += 2.0 * x * x
    assert s1.cost[0] == pytest.approx(cost, rel=1e-12)
    assert np.all(np.diff(s1.s2[0]) <= 0.0)


def test_ce_and_cautious_inputs():
    _, K = lqr_riccati(PRESET, b=0.5)
    assert float(ce_input(PRESET, 0, 1.0, 0.5)) == pytest.approx(-K[0])
    assert float(ce_input(PRESET, 0, 100.0, 0.5)) == -2.0  # clipped
    # cautious with s2 = 0 is CE; with s2 > 0 it is smaller in magnitude
    assert float(cautious_input(PRESET, 3, 1.0, 0.5, 0.0)) == pytest.approx(float(ce_input(PRESET, 3, 1.0, 0.5)))
    assert abs(float(cautious_input(PRESET, 3, 1.0, 0.5, 0.5))) < abs(float(ce_input(PRESET, 3, 1.0, 0.5)))


@pytest.mark.parametrize(
    ("field", "value", "exc", "msg"),
    [
        ("n_x", 2, OutOfRangeError, "n_x: expected an integer >= 4, found 2"),
        ("n_mu", 3.0, InvalidTypeError, "n_mu: expected an integer"),
        ("x_max", 0.0, OutOfRangeError, "x_max: expected a value > 0"),
        ("s2_min", -1.0, OutOfRangeError, "s2_min: expected a value > 0"),
        ("s2_max", 1e-4, OutOfRangeError, "s2_max: expected a value > 0.001"),
        ("mu_max", float("nan"), NonFiniteError, "mu_max"),
        ("u_tol", "small", InvalidTypeError, "u_tol: expected a real number"),
    ],
)
def test_bad_grid(field, value, exc, msg):
    kw = dict(x_max=5.0, n_x=9, mu_min=-2.0, mu_max=3.0, n_mu=9, s2_min=1e-3, s2_max=0.5, n_s2=4)
    kw[field] = value
    with pytest.raises(exc, match=msg):
        DPGrid(**kw)


@pytest.mark.parametrize(
    ("field", "value", "exc", "msg"),
    [
        ("sigma_w2", 0.0, OutOfRangeError, "sigma_w2: expected a value > 0, found 0"),
        ("r", -1.0, OutOfRangeError, "r: expected a value > 0"),
        ("u_max", -2.0, OutOfRangeError, "u_max: expected a value > -2"),
        ("u_min", float("-inf"), NonFiniteError, "u_min"),
        ("T", 0, OutOfRangeError, "T: expected an integer >= 1, found 0"),
        ("a", None, InvalidTypeError, "a: expected a real number"),
    ],
)
def test_bad_problem(field, value, exc, msg):
    kw = dict(a=1.0, sigma_w2=0.25, q=1.0, r=1.0, q_T=1.0, u_min=-2.0, u_max=2.0, T=20)
    kw[field] = value
    with pytest.raises(exc, match=msg):
        ScalarGainProblem(**kw)


def test_bad_calls(known_gain):
    with pytest.raises(InvalidTypeError, match="problem: expected a ScalarGainProblem"):
        solve_bayes_dp("p", known_gain.grid)  # type: ignore[arg-type]
    with pytest.raises(InvalidTypeError, match="grid: expected a DPGrid"):
        solve_bayes_dp(KNOWN, None)  # type: ignore[arg-type]
    with pytest.raises(OutOfRangeError, match="threads: expected an integer >= 1, found 0"):
        solve_bayes_dp(KNOWN, known_gain.grid, threads=0)
    with pytest.raises(OutOfRangeError, match=f"t: expected an integer <= {KNOWN.T - 1}, found {KNOWN.T}"):
        known_gain.policy(KNOWN.T, 1.0, 0.5, 1e-10)
    with pytest.raises(OutOfRangeError, match=f"t: expected an integer <= {KNOWN.T}"):
        known_gain.value(KNOWN.T + 1, 1.0, 0.5, 1e-10)
    with pytest.raises(OutOfRangeError, match="s2: expected variances > 0, found -1"):
        known_gain.value(0, 1.0, 0.5, -1.0)
    with pytest.raises(NonFiniteError, match="x: expected finite values"):
        known_gain.policy(0, np.array([1.0, np.nan]), 0.5, 1e-10)
    with pytest.raises(ShapeError, match="x, mu, s2: expected batch shapes that broadcast"):
        known_gain.value(0, np.zeros(3), np.zeros(2) + 0.5, 1e-10)
    with pytest.raises(OutOfRangeError, match="s2_0: expected a value > 0"):
        simulate_bayes_policy(known_gain, 1.0, 0.5, 0.0, 5, seed=0)
    with pytest.raises(OutOfRangeError, match="episodes: expected an integer >= 1, found 0"):
        simulate_bayes_policy(known_gain, 1.0, 0.5, 1e-10, 0, seed=0)
    with pytest.raises(InvalidTypeError, match="grids: expected a non-empty list"):
        refinement_study(KNOWN, [], 1.0, 0.5, 1e-10)
