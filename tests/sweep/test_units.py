"""dualmpc.sweep.units: the fixed binary tree over episodes, units and what one unit computes."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from dualmpc.exceptions import OutOfRangeError
from dualmpc.results.schema import CONSTRAINED_ONLY, EPISODE_VARIABLES
from dualmpc.study.config import paper_config
from dualmpc.study.run import run_study
from dualmpc.sweep.units import _leaves, combine_nodes, dyadic_cover, reduce_node
from tests.sweep.helpers import EPISODES, GRID, small_sweep


def test_units_cover_every_episode_once():
    sweep = small_sweep(4)
    units = sweep.units()
    assert [u.name for u in units[:2]] == ["p00000_e0000000-0000004.npz", "p00000_e0000004-0000006.npz"]
    assert len(units) == 8 and units == sorted(units)
    for p in sweep.points:
        mine = [u for u in units if u.point == p.index]
        assert [e for u in mine for e in range(u.lo, u.hi)] == list(range(EPISODES))


def test_fixed_tree_is_chunking_free():
    """The reduction alone: random values, random partitions of the episodes -> the same bits."""
    rng = np.random.default_rng(7)
    for E in (1, 2, 5, 13, 64, 100):
        values = rng.standard_normal((E, 5)) * 10.0 ** rng.integers(-3, 4, (E, 5))
        values[rng.random((E, 5)) < 0.1] = np.nan
        results = []
        for _ in range(6):
            cuts = sorted({0, E, *rng.integers(1, E, rng.integers(0, 6)).tolist()}) if E > 1 else [0, 1]
            nodes = {}
            for a, b in itertools.pairwise(cuts):
                cover = dyadic_cover(a, b)
                covered = [e for j, k in cover for e in range(k << j, (k + 1) << j)]
                assert covered == list(range(a, b))  # the cover is exact and ordered
                for j, k in cover:
                    nodes[(j, k)] = reduce_node(values[k << j : (k + 1) << j])
            results.append(combine_nodes(nodes, 5))
        for r in results[1:]:
            for x, y in zip(r, results[0], strict=True):
                assert np.array_equal(x, y)
        n, mean, m2 = results[0]
        assert np.array_equal(n, _leaves(values)[0].sum(axis=0))
        for c in range(5):
            col = values[:, c][~np.isnan(values[:, c])]
            if col.size:  # rounding of the pairwise merges vs numpy's two-pass sums only
                np.testing.assert_allclose(mean[c], col.mean(), rtol=1e-12, atol=1e-15 * np.abs(col).max())
                np.testing.assert_allclose(m2[c], ((col - col.mean()) ** 2).sum(), rtol=1e-10, atol=1e-300)


def test_agrees_with_run_study(ref):
    """Per-episode statistics are run_study's bits; per-time statistics agree with its summary form."""
    _, ds = ref
    sweep = small_sweep()
    for p in sweep.points:
        at = {"alpha": p.grid_index[0], "N": p.grid_index[1]}
        assert p.assignment == {"study.alpha": GRID["study.alpha"][at["alpha"]], "cost.N": GRID["cost.N"][at["N"]]}
        full = run_study(p.config, backend="numba")  # the sweep's pinned backend
        for name in [*(n for n in EPISODE_VARIABLES if n not in CONSTRAINED_ONLY), "post_E_par", "ep_post_J_final"]:
            np.testing.assert_array_equal(ds[name].isel(at).values, full[name].values, err_msg=name)
        summ = run_study(p.config, summary=True, backend="numba")
        for name in ("J_reg", "x", "S", "E_par", "tr_Sigma", "nonconvex_dual", "post_J_reg", "u"):
            a, b = ds[name].isel(at), summ[name]
            for stat in ("min", "max", "q05", "q25", "q50", "q75", "q95"):  # order-free: exact
                np.testing.assert_array_equal(a.sel(stat=stat).values, b.sel(stat=stat).values, err_msg=name)
            for stat in ("mean", "std"):
                # the fixed tree adds episodes pairwise, run_study sequentially: rounding only
                scale = np.nanmax(np.abs(b.sel(stat="mean").values)) + 1.0
                np.testing.assert_allclose(
                    a.sel(stat=stat).values, b.sel(stat=stat).values, rtol=1e-12, atol=1e-13 * scale, err_msg=name
                )


def test_episode_range_of_run_study():
    """run_study(episode_range=(a, b)) gives episodes a..b-1 of the whole study, in both forms."""
    cfg = paper_config().replace(steps=8, episodes=5)
    full = run_study(cfg)
    part = run_study(cfg, episode_range=(2, 5))
    assert part.sizes["episode"] == 3
    for name in ("x", "u", "J_reg", "ep_J_final", "post_J_reg", "w"):
        np.testing.assert_array_equal(part[name].values, full[name].isel(episode=slice(2, 5)).values, err_msg=name)
    summ = run_study(cfg, summary=True, chunk_episodes=2, episode_range=(1, 4))
    np.testing.assert_array_equal(summ["ep_J_final"].values, full["ep_J_final"].isel(episode=slice(1, 4)).values)
    np.testing.assert_array_equal(
        summ["J_reg"].sel(stat="max").values[:, :8],
        full["J_reg"].isel(episode=slice(1, 4)).max("episode").values[:, :8],
    )
    for bad, match in [((3, 3), r"episode_range\[1\]: expected an integer >= 4"), ((0, 6), r"episode_range\[1\]: expected an integer <= 5"),
                       ((-1, 2), r"episode_range\[0\]: expected an integer >= 0")]:  # fmt: skip
        with pytest.raises(OutOfRangeError, match=match):
            run_study(cfg, episode_range=bad)
