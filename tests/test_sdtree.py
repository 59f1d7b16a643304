"""The SD-tree guide: its quadtrees' densities and samples, building, and rendering with it
(unbiased, unguided where it holds no data, deterministic)."""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from scipy import stats

from rendering.driver import RenderSettings, render, train_guide
from rendering.guiding.guide import make_guide
from rendering.guiding.sdtree import SDTreeGuide
from rendering.guiding.sdtree_numba import direction_to_square, square_to_direction
from rendering.image import rel_mse
from rendering.scene.builtin import builtin_scene

CORNELL = builtin_scene("cornell-box")


def _trained(scene=CORNELL, spp=16, size=8, **kw):
    guide = SDTreeGuide.for_scene(scene, spatial_threshold=kw.pop("spatial_threshold", 50), **kw)
    train_guide(scene, RenderSettings(width=size, height=size), guide, spp)
    return guide


def _square_grid(m):
    t = (np.arange(m) + 0.5) / m
    uu, vv = np.meshgrid(t, t, indexing="xy")
    return uu.ravel(), vv.ravel()


def _directions(u, v):
    return np.array([square_to_direction(a, b) for a, b in zip(u, v)])


def test_cylindrical_map_is_an_area_preserving_bijection():
    rng = np.random.default_rng(0)
    uv = rng.random((5000, 2))
    w = _directions(uv[:, 0], uv[:, 1])
    np.testing.assert_allclose(np.linalg.norm(w, axis=1), 1, atol=1e-12)
    back = np.array([direction_to_square(*d) for d in w])
    np.testing.assert_allclose(back, uv, atol=1e-9)
    # equal areas of the square are equal solid angles: z = 2u - 1 is uniform on [-1, 1]
    assert stats.kstest(w[:, 2], stats.uniform(-1, 2).cdf).pvalue > 1e-3


@pytest.mark.slow
def test_trained_tree_is_refined_where_the_light_comes_from():
    guide = _trained(spp=32)
    s = guide.stats()
    assert s["leaves"] > 1 and s["quadtree_nodes"] > s["leaves"] and s["iterations"] == 6
    arrays = (
        guide.s_child,
        guide.s_axis,
        guide.s_dtree,
        guide.d_child,
        guide.d_energy,
        guide.d_start,
        guide.d_beta,
    )
    assert s["bytes"] == sum(a.nbytes for a in arrays)
    # every leaf of the spatial tree holds one quadtree, interior nodes none
    leaves = guide.s_child[:, 0] < 0
    assert (guide.s_dtree[leaves] >= 0).all() and (guide.s_dtree[~leaves] == -1).all()
    assert sorted(guide.s_dtree[leaves]) == list(range(leaves.sum()))


@pytest.mark.slow
def test_pdf_integrates_to_one_and_matches_its_samples():
    guide = _trained(spp=32)
    point = np.array([[0.0, -0.99, 0.0]])  # on the floor below the light: a peaked distribution
    up = np.array([[0.0, 1.0, 0.0]])
    u, v = _square_grid(1024)
    w = _directions(u, v)
    pdf = guide.pdf(np.repeat(point, len(w), 0), np.repeat(up, len(w), 0), w)
    assert abs(pdf.mean() * 4 * math.pi - 1) < 1e-3  # dw = 4 pi du dv
    assert pdf.max() * 4 * math.pi > 8  # learned, far from uniform (4 pi pdf = 1)
    # chi-square: 20000 samples in 8 x 8 bins of the square against the pdf's bin masses
    n, bins = 20000, 8
    rng = np.random.default_rng(1)
    samples, p_samples = guide.sample(np.repeat(point, n, 0), np.repeat(up, n, 0), rng.random((n, 2)))
    np.testing.assert_allclose(p_samples, guide.pdf(np.repeat(point, n, 0), np.repeat(up, n, 0), samples))
    sq = np.array([direction_to_square(*d) for d in samples])
    observed = np.histogram2d(sq[:, 0], sq[:, 1], bins=bins, range=[[0, 1], [0, 1]])[0].ravel()
    mass = np.histogram2d(u, v, bins=bins, range=[[0, 1], [0, 1]], weights=pdf)[0].ravel()
    expected = mass / mass.sum() * n
    keep = expected > 5
    assert observed[~keep].sum() <= 5 * max((~keep).sum(), 1)
    chi2 = ((observed[keep] - expected[keep]) ** 2 / expected[keep]).sum()
    assert stats.chi2.sf(chi2, keep.sum() - 1) > 1e-3


@pytest.mark.slow
def test_empty_guide_is_uniform_and_renders_the_unguided_image_bit_for_bit():
    guide = SDTreeGuide.for_scene(CORNELL)
    w = _directions(*_square_grid(16))
    np.testing.assert_allclose(guide.pdf(np.zeros((len(w), 3)), w, w), 1 / (4 * math.pi))
    settings = RenderSettings(width=8, height=8, spp=8, seed=2)
    guide.learning = False
    assert torch.equal(render(CORNELL, settings, guide=guide).image, render(CORNELL, settings).image)


@pytest.mark.slow
@pytest.mark.parametrize(
    "scene_name, strategy, tol", [("cornell-box", "mis", 2e-3), ("uplight", "bsdf", 1e-2)]
)
def test_sd_guided_and_unguided_agree_and_are_deterministic(scene_name, strategy, tol):
    scene = builtin_scene(scene_name)
    settings = RenderSettings(width=2, height=2, spp=8192, seed=3, strategy=strategy)
    plain = render(scene, settings).image
    guided = render(scene, settings, guide=SDTreeGuide.for_scene(scene, spatial_threshold=50))
    assert len(guided.stats["iterations"]) == 14 and guided.stats["guiding"]["method"] == "sd-tree"
    assert abs(sum(it["weight"] for it in guided.stats["iterations"]) - 1) < 1e-12
    assert rel_mse(guided.image, plain) < tol
    again = render(scene, settings, guide=SDTreeGuide.for_scene(scene, spatial_threshold=50)).image
    assert torch.equal(guided.image, again)


@pytest.mark.slow
def test_frozen_tree_renders_the_same_image_and_is_not_changed():
    guide = _trained(spp=64)
    guide.learning = False
    before = (guide.d_energy.copy(), guide.s_child.copy())
    settings = RenderSettings(width=2, height=2, spp=8192, seed=5)
    frozen = render(CORNELL, settings, guide=guide)
    assert np.array_equal(guide.d_energy, before[0]) and np.array_equal(guide.s_child, before[1])
    assert len(frozen.stats["iterations"]) == 1
    assert rel_mse(frozen.image, render(CORNELL, settings).image) < 2e-3


def _records(values, cos=0.5, p=0.3, p_tree=0.0):
    u, v = np.array([0.1, 0.6, 0.9]), np.array([0.2, 0.7, 0.4])
    sd = np.stack([u, v, np.asarray(values, dtype=np.float64), *(np.full(3, x) for x in (cos, p, p_tree))], 1)
    return {"records": (np.zeros(3, dtype=np.int64), sd)}


def test_records_with_zero_huge_or_non_finite_radiance():
    guide = SDTreeGuide.for_scene(CORNELL)
    guide.record(_records(np.zeros(3)))
    guide.build(1)
    assert guide.stats()["quadtree_nodes"] == 6  # no energy: one root per tree, unguided there
    guide.record(_records([1e30, 1e-30, 0.0]))
    guide.build(1)
    w = _directions(*_square_grid(256))
    pdf = guide.pdf(np.zeros((len(w), 3)), np.tile([-1.0, 0.0, 0.0], (len(w), 1)), w)
    assert np.isfinite(pdf).all() and abs(pdf.mean() * 4 * math.pi - 1) < 1e-9
    assert abs(pdf.max() * 4 * math.pi - 4) < 1e-9  # a root of 4 quadrants, all energy in one
    with pytest.raises(RuntimeError, match="non-finite"):
        guide.record(_records([1.0, float("nan"), 1.0]))


def test_clamped_records_keep_one_lucky_record_from_holding_the_tree():
    """With clamp = c a record's L is at most c times its call's mean nonzero L: among
    1000 records of L = 1 (one quadrant) one of L = 1e6 (another) holds 99.9 % of an
    unclamped tree's energy and only cap / (cap + 1000) of a clamped one's."""
    n = 1000
    sd = np.tile([0.9, 0.9, 1.0, 0.5, 0.3, 0.0], (n + 1, 1))
    sd[0, :3] = 0.1, 0.1, 1e6
    shares = {}
    for clamp in (0.0, 2.0):
        guide = SDTreeGuide.for_scene(CORNELL, clamp=clamp)
        guide.record({"records": (np.zeros(n + 1, dtype=np.int64), sd.copy())})
        energy = guide.b_energy[guide.b_start[0]]
        shares[clamp] = energy[0] / energy.sum()
    assert shares[0.0] > 0.999
    cap = 2.0 * (1e6 + n) / (n + 1)
    assert shares[2.0] == pytest.approx(cap / (cap + n))
    with pytest.raises(ValueError, match="clamp"):
        SDTreeGuide.for_scene(CORNELL, clamp=-1.0)


def test_a_tree_stops_guiding_where_its_records_say_it_does_not_pay():
    # records drawn by cosine sampling (p = cos / pi) where the tree's pdf is far below the
    # cosine's: the mixture's variance is above cosine sampling's, so beta becomes 0 (the
    # radiance varies, so that cosine sampling's variance is not 0 up to rounding)
    guide = SDTreeGuide.for_scene(CORNELL)
    cos, radiance = 0.5, np.array([1.0, 2.0, 3.0])
    guide.record(_records(radiance, cos=cos, p=cos / math.pi, p_tree=1e-3))
    guide.build(1)
    assert guide.d_beta[0] == 0
    guide.record(_records(radiance, cos=cos, p=cos / math.pi, p_tree=10.0))  # a tree that pays
    guide.build(1)
    assert guide.d_beta[0] == guide.beta and guide.stats()["guiding_leaves"] >= 1


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"beta": 0.0}, "beta"),
        ({"spatial_threshold": 0.5}, "spatial_threshold"),
        ({"rho": 1.0}, "rho"),
        ({"max_depth": 0}, "max_depth"),
        ({"box": ((0, 0, 0), (0, 1, 1))}, "box"),
    ],
)
def test_bad_sd_tree_parameters(kw, match):
    with pytest.raises(ValueError, match=match):
        SDTreeGuide(**{"box": ((-1, -1, -1), (1, 1, 1)), **kw})


def test_sd_tree_refuses_the_torch_core_and_make_guide_refuses_unknown_methods():
    guide = make_guide("sd-tree", CORNELL, {"spatial_threshold": 100, "rows": None})
    assert isinstance(guide, SDTreeGuide) and guide.spatial_threshold == 100 and guide.beta == 0.3
    with pytest.raises(ValueError, match="sd-tree has no option cell_size, rows"):
        make_guide("sd-tree", CORNELL, {"cell_size": 0.3, "rows": 4})
    with pytest.raises(ValueError, match="compiled core"):
        render(CORNELL, RenderSettings(width=2, height=2, spp=1, core="torch"), guide=guide)
    with pytest.raises(ValueError, match="q-learning, sd-tree"):
        make_guide("pgl", CORNELL)


@pytest.mark.slow
def test_time_budget_keeps_half_for_the_final_iteration():
    scene = builtin_scene("door")
    r = render(
        scene,
        RenderSettings(width=16, height=16),
        guide=SDTreeGuide.for_scene(scene),
        time_budget=1.0,
        fallback=False,  # the schedule alone (tests/test_guide_fallback.py has the probe's)
    )
    its = r.stats["iterations"]
    training = sum(it["seconds"] for it in its[:-1])
    # training stops when the next iteration is predicted to end after half the budget (the
    # prediction, from the last iteration's seconds per pass, may be short by a little)
    assert len(its) >= 2 and training <= 0.5 + 0.3 and r.stats["seconds"] < 1.3
    assert [it["passes"] for it in its[:-1]] == [1 << max(k - 1, 0) for k in range(len(its) - 1)]
    assert r.stats["spp"] == sum(it["passes"] for it in its) and all(it["guided"] for it in its)


@pytest.mark.slow
def test_each_guide_runs_at_its_own_defaults_through_the_cli(tmp_path, capsys):
    """--guiding sd-tree records the SD-tree's own options (beta 0.3), not the Q-guide's
    (0.5); a flag of the other guide is refused; a given flag reaches its guide."""
    from rendering.cli import main
    from rendering.guiding import QLearningOptions, SDTreeOptions

    base = [
        "render",
        "--scene",
        "cornell-box",
        "--width",
        "8",
        "--height",
        "8",
        "--spp",
        "4",
        "--no-progress",
    ]
    for method, defaults in (("sd-tree", SDTreeOptions()), ("q-learning", QLearningOptions())):
        out = tmp_path / f"{method}.exr"
        assert main([*base, "--guiding", method, "--out", str(out)]) == 0
        recorded = json.loads(out.with_suffix(".json").read_text())["guiding"]["options"]
        expected = dataclasses.asdict(defaults)
        if method == "q-learning":
            expected["cell_size"] = recorded["cell_size"]  # None: resolved from the scene's extent
        assert recorded == expected
    assert SDTreeOptions().beta == 0.3 and QLearningOptions().beta == 0.5
    out = tmp_path / "given.exr"
    assert (
        main([*base, "--guiding", "sd-tree", "--guide-beta", "0.4", "--guide-rho", "0.05", "--out", str(out)])
        == 0
    )
    recorded = json.loads(out.with_suffix(".json").read_text())["guiding"]["options"]
    assert recorded["beta"] == 0.4 and recorded["rho"] == 0.05
    capsys.readouterr()
    assert main([*base, "--guiding", "sd-tree", "--guide-rows", "4", "--out", str(tmp_path / "x.exr")]) == 2
    assert "--guide-rows: not an option of --guiding sd-tree" in capsys.readouterr().err


@pytest.mark.slow
def test_records_are_unbiased_under_russian_roulette():
    """A record of a segment that survived the roulette with probability q carries L / q, so
    the trees learn the same energy with roulette as without (it was 0.76x without the 1/q;
    with the trees' statistics kept across iterations, over 16 seeds: 0.999 +- 0.002)."""
    energies = []
    for rr_depth in (1, 100):  # roulette from the first bounce, or never
        guide = SDTreeGuide.for_scene(CORNELL)
        settings = RenderSettings(width=16, height=16, spp=256, rr_depth=rr_depth, max_depth=2)
        render(CORNELL, settings, guide=guide, train_only=True)
        energies.append(guide.d_energy[guide.d_start[:-1]].sum())
    assert abs(energies[0] / energies[1] - 1) < 0.03
