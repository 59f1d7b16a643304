"""The SD-tree's PPG 2019 additions: the stochastic spatial filter, the directional box
splat and the share learnt per tree (each against what it must conserve or do, and the
image unbiased with all of them on)."""

import math

import numpy as np
import pytest
import torch

from rendering.driver import RenderSettings, render
from rendering.guiding.sdtree import SDTreeGuide
from rendering.guiding.sdtree_numba import RECORD_COLUMNS
from rendering.image import rel_mse
from rendering.scene.builtin import builtin_scene

CORNELL = builtin_scene("cornell-box")


def _records(n, u, v, radiance=1.0, cos=0.5, p=0.3, p_tree=0.0, point=(0.0, -0.5, 0.0), cls=3):
    sd = np.zeros((n, RECORD_COLUMNS))
    sd[:, 0], sd[:, 1], sd[:, 2], sd[:, 3], sd[:, 4], sd[:, 5] = u, v, radiance, cos, p, p_tree
    sd[:, 6:9], sd[:, 9] = point, cls
    return sd


def _record(guide, sd, trees=None):
    if trees is None:  # the tree the compiled core would name: the leaf at the record's vertex
        from rendering.guiding.sdtree_kernels import leaf_of

        trees = np.array(
            [
                guide.s_dtree[leaf_of(guide.s_child, guide.s_axis, guide.box, r[6:9], _normal(r[9]))]
                for r in sd
            ]
        )
    guide.record({"records": (trees.astype(np.int64), sd.copy())})


def _normal(cls):
    n = np.zeros(3)
    n[int(cls) // 2] = 1.0 if int(cls) % 2 else -1.0
    return n


def _refined_guide(**kw):
    """A guide whose floor tree (class 3, normal +y) has a refined quadtree and whose space is
    split: 4000 records at one direction, one build (and, unless ``decay`` is given, the
    new building trees empty, so that a test counts its own records' energy alone)."""
    kw.setdefault("decay", 0.0)
    guide = SDTreeGuide.for_scene(CORNELL, spatial_threshold=100, **kw)
    rng = np.random.default_rng(0)
    n = 4000
    sd = _records(n, 0.8 + 0.01 * rng.random(n), 0.3 + 0.01 * rng.random(n))
    sd[:, 6:9] = rng.uniform(-0.9, 0.9, (n, 3)) * [1, 0, 1] + [0, -0.99, 0]
    _record(guide, sd)
    guide.build(1)
    return guide


def _root_energy(guide, tree):
    return guide.b_energy[guide.b_start[tree]].sum()


def test_box_splat_conserves_energy_and_keeps_every_level_the_sum_of_its_children():
    guide = _refined_guide(directional_filter="box")
    tree = 3  # a floor tree (its halves copy its quadtree and keep index 3 for one of them)
    first = guide.b_start[tree]
    assert guide.b_start[tree + 1] - first > 4  # a refined quadtree to splat into
    # a record at the centre of the square: its box lies inside, so all of its energy stays
    p, cos, radiance = 0.25, 0.5, 2.0
    guide.record({"records": (np.array([tree]), _records(1, 0.5, 0.5, radiance, cos, p))})
    assert _root_energy(guide, tree) == pytest.approx(radiance * cos / p, rel=1e-12)
    # a node's quadrant energy is the sum of its child's four (the sampler reads every level)
    rows = np.arange(first, guide.b_start[tree + 1])
    for row in rows:
        for q in range(4):
            child = guide.b_child[row, q]
            if child >= 0:
                assert guide.b_energy[row, q] == pytest.approx(guide.b_energy[first + child].sum(), rel=1e-12)
    # it is spread over several leaves where the tree is fine around it, one leaf with "nearest"
    touched = (guide.b_energy[rows] > 0).sum()
    nearest = _refined_guide()
    nearest.record({"records": (np.array([tree]), _records(1, 0.5, 0.5, radiance, cos, p))})
    assert touched > (nearest.b_energy[rows] > 0).sum()
    # near the square's edge the part of the box outside [0, 1]^2 is dropped (as PPG does)
    edge = _refined_guide(directional_filter="box")
    edge.record({"records": (np.array([tree]), _records(1, 1e-9, 0.5, radiance, cos, p))})
    assert 0 < _root_energy(edge, tree) < radiance * cos / p


def test_stochastic_spatial_filter_spreads_records_over_neighbouring_leaves_deterministically():
    def spread(seed, spatial_filter):
        guide = _refined_guide(spatial_filter=spatial_filter, seed=seed)
        assert guide.stats()["leaves"] > 8
        sd = _records(2000, 0.5, 0.5, point=(0.0, -0.99, 0.0))
        _record(guide, sd)
        return guide.counts.copy(), np.array([_root_energy(guide, t) for t in range(len(guide.counts))])

    counts, energy = spread(1, "stochastic")
    assert counts.sum() == 2000 and energy.sum() == pytest.approx(2000 * 0.5 / 0.3)
    assert (counts > 0).sum() > 1  # the leaves the vertex's leaf borders got some
    plain_counts, _ = spread(1, "nearest")
    assert (plain_counts > 0).sum() == 1
    again, _ = spread(1, "stochastic")
    other, _ = spread(2, "stochastic")
    assert np.array_equal(counts, again) and not np.array_equal(counts, other)
    with pytest.raises(ValueError, match="stochastic spatial filter needs"):
        guide = SDTreeGuide.for_scene(CORNELL, spatial_filter="stochastic")
        guide.record({"records": (np.zeros(1, dtype=np.int64), np.ones((1, 6)))})


def _share_after(p_tree_of, steps=3000, share_loss="kl"):
    """The learnt share of tree 0 after ``steps`` records drawn from the mixture at beta 0.3,
    f = cos / pi (L = 1), the tree's pdf of each direction p_tree_of(cos)."""
    guide = SDTreeGuide.for_scene(CORNELL, share_loss=share_loss)
    rng = np.random.default_rng(3)
    cos = np.sqrt(rng.random(steps))  # cosine-distributed directions, pdf cos / pi
    p_tree = p_tree_of(cos)
    p_mix = 0.3 * p_tree + 0.7 * cos / math.pi
    sd = _records(steps, 0.5, 0.5, 1.0, cos, p_mix, p_tree)
    guide.record({"records": (np.zeros(steps, dtype=np.int64), sd)})
    return float(guide.d_beta[0])


def test_learnt_share_falls_where_cosine_sampling_is_already_exact():
    # L = 1: f / (cos / pi) is constant, so any other tree only adds variance: its share
    # must go down from 0.3, for a lobe tree and for one with almost no mass anywhere
    lobe = 41 / (2 * math.pi)  # cos^40, normalised on the hemisphere
    for loss in ("kl", "variance"):
        assert _share_after(lambda c: lobe * c**40, share_loss=loss) < 0.2
        assert _share_after(lambda c: np.full_like(c, 1e-3), share_loss=loss) < 0.2


@pytest.mark.parametrize("scale", [1e-6, 1.0, 1e6])
def test_learnt_share_rises_where_the_tree_holds_the_light_at_any_brightness(scale):
    """Radiance from one small cone: a tree with its mass there is worth sampling, so the
    share rises from 0.3; the step divides by the tree's mean, so the scene's brightness
    does not change it."""
    rng = np.random.default_rng(4)
    n = 4000
    cone = 0.02  # the light's solid angle around the normal, sr
    from_tree = rng.random(n) < 0.3  # draws from the mixture at 0.3: uniform in the cone, or cosine
    cos = np.where(from_tree, 1 - rng.random(n) * cone / (2 * math.pi), np.sqrt(rng.random(n)))
    inside = cos > 1 - cone / (2 * math.pi)
    p_tree = np.where(inside, 1 / cone, 1e-6)
    p_mix = 0.3 * p_tree + 0.7 * cos / math.pi
    guide = SDTreeGuide.for_scene(CORNELL, share_loss="kl")
    sd = _records(n, 0.5, 0.5, np.where(inside, scale, 0.0), cos, p_mix, p_tree)
    guide.record({"records": (np.zeros(n, dtype=np.int64), sd)})
    assert guide.d_beta[0] > 0.6
    assert guide.share[0, 4] / guide.share[0, 5] == pytest.approx(np.mean(sd[:, 2] * cos / math.pi / p_mix))


def test_decay_starts_the_next_trees_from_the_energies_just_learnt():
    recorded = 4000 * 0.5 / 0.3  # _refined_guide's records: L 1, cos 0.5, p 0.3
    reset, kept = _refined_guide(decay=0.0), _refined_guide(decay=0.5)
    assert not reset.b_energy.any()  # PPG's reset
    assert kept.stats()["leaves"] > 6  # the floor's leaf was halved: its halves share its energies
    roots = [_root_energy(kept, t) for t in range(len(kept.counts))]
    assert sum(roots) == pytest.approx(0.5 * recorded, rel=1e-12)
    for row in range(kept.b_child.shape[0]):  # still every level the sum of its children
        tree = np.searchsorted(kept.b_start, row, side="right") - 1
        for q in range(4):
            child = kept.b_child[row, q]
            if child >= 0:
                below = kept.b_energy[kept.b_start[tree] + child].sum()
                assert kept.b_energy[row, q] == pytest.approx(below, rel=1e-12)
    np.testing.assert_array_equal(kept.b_child, reset.b_child)  # decay changes no structure


@pytest.mark.parametrize("decay, first_share", [(0.0, 0.0), (0.5, 0.2), (1.0, 1 / 3)])
def test_decayed_trees_remember_the_light_an_earlier_iteration_found(decay, first_share):
    """Iteration 1 (1 pass) finds light at (0.8, 0.3), root quadrant 1; iteration 2 (2
    passes, twice the records) finds as much per pass at (0.2, 0.7), quadrant 2: the trees
    built after iteration 2 sample the first light only if the statistics are kept, with
    the share d E_1 / (d E_1 + E_2)."""
    guide = SDTreeGuide.for_scene(CORNELL, decay=decay)
    for it, (u, v) in enumerate([(0.8, 0.3), (0.2, 0.7)]):
        _record(guide, _records(1000 * 2**it, u, v))
        guide.build(2**it)
    root = guide.d_energy[guide.d_start[3]]  # the floor's tree (class 3), never halved here
    assert root[1] / root.sum() == pytest.approx(first_share, rel=1e-9, abs=1e-12)
    assert root[2] / root.sum() == pytest.approx(1 - first_share, rel=1e-9)


@pytest.mark.slow
def test_every_option_keeps_the_image_unbiased_and_deterministic():
    settings = RenderSettings(width=2, height=2, spp=8192, seed=3)
    plain = render(CORNELL, settings).image
    kw = dict(
        spatial_threshold=50,
        spatial_filter="stochastic",
        directional_filter="box",
        share_loss="kl",
        decay=0.5,
    )
    guided = render(CORNELL, settings, guide=SDTreeGuide.for_scene(CORNELL, **kw))
    stats = guided.stats["guiding"]
    assert stats["spatial_filter"] == "stochastic" and stats["share_loss"] == "kl"
    assert 0 < stats["share_mean"] < 1
    assert rel_mse(guided.image, plain) < 2e-3
    again = render(CORNELL, settings, guide=SDTreeGuide.for_scene(CORNELL, **kw)).image
    assert torch.equal(guided.image, again)


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"spatial_filter": "box"}, "spatial_filter='box': expected one of nearest, stochastic"),
        ({"directional_filter": "tent"}, "directional_filter"),
        ({"share_loss": "l1"}, "share_loss"),
        ({"decay": 1.5}, r"decay=1.5: the share of its energies a tree keeps must be in \[0, 1\]"),
    ],
)
def test_bad_filter_and_share_options_are_refused_naming_them(kw, match):
    with pytest.raises(ValueError, match=match):
        SDTreeGuide.for_scene(CORNELL, **kw)


@pytest.mark.slow
def test_cli_flags_reach_the_filters_and_a_bad_value_is_named(tmp_path, capsys):
    import json

    from rendering.cli import main

    base = "render --scene cornell-box --width 8 --height 8 --spp 8 --no-progress --guiding sd-tree".split()
    flags = "--guide-spatial-filter stochastic --guide-directional-filter box".split()
    out = tmp_path / "f.exr"
    given = "--guide-share-loss variance --guide-seed 5 --guide-decay 0.25".split()
    assert main([*base, *flags, *given, "--out", str(out)]) == 0
    recorded = json.loads(out.with_suffix(".json").read_text())["guiding"]
    assert recorded["options"]["spatial_filter"] == "stochastic" and recorded["options"]["seed"] == 5
    assert recorded["options"]["decay"] == 0.25
    assert recorded["directional_filter"] == "box" and recorded["share_loss"] == "variance"
    capsys.readouterr()
    assert main([*base, *flags, "--guide-share-loss", "kld", "--out", str(tmp_path / "g.exr")]) == 2
    assert "share_loss='kld': expected one of none, kl, variance" in capsys.readouterr().err


@pytest.mark.slow
def test_guide_options_benchmark_compares_configs_over_seeds(tmp_path, monkeypatch, capsys):
    import json

    from rendering.cli import main

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    configs = '{"defaults": {}, "box": {"directional_filter": "box", "share_loss": "kl", "fallback": true}}'
    # references far above what 0.2 s reaches, so that unguided's corrected error is > 0
    args = "bench guide-options --scenes cornell-box --size 8 --budget 0.2 --seeds 1,2 --reference-spp 16384"
    assert main([*args.split(), "--configs", configs, "--out", str(tmp_path)]) == 0
    result = json.loads((tmp_path / "guide_options.json").read_text())
    assert result["method"] == "sd-tree" and result["seeds"] == [1, 2]
    rows = result["rows"]
    assert len(rows) == 3 * 2 and {r["config"] for r in rows} == {"unguided", "defaults", "box"}
    summary = result["summary"]["cornell-box"]
    plain = np.median([r["rel_mse"] for r in rows if r["config"] == "unguided"])
    box = [r["rel_mse"] for r in rows if r["config"] == "box"]
    assert summary["box"]["rel_mse_ratio"] == pytest.approx(np.median(box) / plain)
    assert summary["box"]["share_mean"] is not None and summary["unguided"]["share_mean"] is None
    # the fallback only where a configuration asks for it: its rows start with the unguided probe
    assert all(g in (True, False) for g in summary["box"]["guided_final"])
    assert (
        summary["defaults"]["guided_final"] == [True, True]
        and summary["unguided"]["guided_final"] == [None] * 2
    )
    assert (tmp_path / "guide_options.png").is_file() and (tmp_path / "guide_options.csv").is_file()
    assert "relMSE ratio" in capsys.readouterr().out
    # bad configurations are named before any render
    again = ["--out", str(tmp_path), "--overwrite"]
    assert main([*args.split(), "--configs", "[1]", *again]) == 2
    assert "--configs '[1]': expected a non-empty JSON object" in capsys.readouterr().err
    assert main([*args.split(), "--configs", '{"a": {"rows": 4}}', *again]) == 2
    assert "sd-tree has no option rows" in capsys.readouterr().err
    assert main([*args.split(), "--configs", '{"a": {"fallback": 1}}', *again]) == 2
    assert "fallback=1: expected true or false" in capsys.readouterr().err
