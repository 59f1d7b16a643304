"""The compiled tracer core (numba) against the torch reference: samples, BVH hits, images."""

import copy
import math

import numpy as np
import pytest
import torch

from mcnn.qmc import uniform_from_hash
from rendering.driver import RenderSettings, render, train_guide
from rendering.salts import SALT_ROULETTE
from rendering.scene.builtin import CORNELL_BOX, builtin_scene
from rendering.scene.bvh import build_bvh, primitive_boxes
from rendering.scene.description import scene_from_dict
from rendering.scene.packed import pack
from rendering.tracer.intersect import intersect
from rendering.tracer.intersect_numba import nearest_hits
from rendering.tracer.sampler import IndependentSampler, SobolSampler
from rendering.tracer.sampler_numba import GOLDEN, INV_2_32, TABLES, dimension_set, hash_combine


def sphere_scene() -> dict:
    """The Cornell box with a sphere in it, moved far from the origin (a packed offset)."""
    d = copy.deepcopy(CORNELL_BOX)
    d["shapes"].append({"type": "sphere", "center": [-0.4, -0.6, 0.3], "radius": 0.35, "material": "white"})
    return d


@pytest.mark.parametrize("sampler_code, sampler", [(0, SobolSampler), (1, IndependentSampler)])
def test_compiled_samples_are_the_torch_samplers_bit_for_bit(sampler_code, sampler):
    g = torch.Generator().manual_seed(1)
    pixel, sample = (
        torch.randint(0, 1 << 20, (200,), generator=g),
        torch.randint(0, 1 << 16, (200,), generator=g),
    )
    for seed in (0, 987654321, 2**62 + 7):
        for dim_set in (0, 1, 6):
            expected = sampler(seed).get(pixel, sample, dim_set, 4).numpy()
            got = np.array(
                [
                    dimension_set(sampler_code, seed, int(p), int(s), dim_set, 4, TABLES)
                    for p, s in zip(pixel, sample)
                ]
            )
            assert np.array_equal(got, expected)
            two = dimension_set(sampler_code, seed, int(pixel[0]), int(sample[0]), dim_set, 2, TABLES)
            assert two[:2] == tuple(expected[0, :2])
        # Russian roulette's hashed number: uniform_from_hash(seed, pixel, sample, SALT, depth)
        h = GOLDEN
        for key in (seed, int(pixel[0]), int(sample[0]), SALT_ROULETTE, 3):
            h = hash_combine(h, key)
        assert h * INV_2_32 == float(uniform_from_hash(seed, pixel[0], sample[0], SALT_ROULETTE, 3))


def test_bvh_holds_every_primitive_once_inside_its_leaf_boxes():
    packed = pack(builtin_scene("boxes")).tensors
    bvh = build_bvh(packed)
    lo, hi = primitive_boxes(packed)
    assert sorted(bvh.order.tolist()) == list(range(606))
    assert bvh.depth() <= 2 * math.ceil(math.log2(606))  # SAH trees are not balanced, but not lists
    for node in np.nonzero(bvh.second < 0)[0]:
        ids = bvh.order[bvh.start[node] : bvh.start[node] + bvh.count[node]]
        assert (lo[ids] >= bvh.lo[node]).all() and (hi[ids] <= bvh.hi[node]).all()


@pytest.mark.parametrize("name", ["boxes", "sphere"])
def test_bvh_nearest_hits_match_brute_force(name):
    scene = builtin_scene("boxes") if name == "boxes" else scene_from_dict(sphere_scene())
    packed_scene = pack(scene)
    packed, compiled = packed_scene.tensors, packed_scene.compiled
    g = torch.Generator().manual_seed(0)
    o = (torch.rand(20000, 3, generator=g, dtype=torch.float64) * 1.9 - 0.95) * torch.tensor([1.0, 1.0, 1.0])
    d = torch.randn(20000, 3, generator=g, dtype=torch.float64)
    d = d / d.norm(dim=1, keepdim=True)
    reference = intersect(packed, o, d, 0.0)
    t, prim = nearest_hits(compiled, o.numpy(), d.numpy())
    found = reference.found.numpy()
    assert np.array_equal(np.isfinite(t), found)
    np.testing.assert_allclose(t[found], reference.t.numpy()[found], rtol=1e-4, atol=1e-6)  # float32 there
    # ties (same t, asserted above): shared edges, and box bottoms that lie on the floor
    assert (prim[found] == reference.shape.numpy()[found]).mean() > 0.99
    # shadow rays: some hit before t_max exactly when the nearest hit lies before it
    t_max = np.full(20000, 0.5)
    _, blocker = nearest_hits(compiled, o.numpy(), d.numpy(), t_max=t_max, any_hit=True)
    assert np.array_equal(blocker >= 0, t < 0.5)


@pytest.mark.parametrize("strategy", ["mis", "nee", "bsdf"])
@pytest.mark.parametrize("sampler", ["sobol", "independent"])
def test_compiled_core_renders_the_torch_image(strategy, sampler):
    scene = scene_from_dict(sphere_scene())
    settings = RenderSettings(
        width=20, height=14, spp=6, max_depth=5, strategy=strategy, sampler=sampler, seed=3
    )
    fast = render(scene, settings)
    slow = render(scene, RenderSettings(**{**settings.__dict__, "core": "torch"}))
    assert fast.stats["core"] == "numba" and slow.stats["core"] == "torch"
    # the same paths (same samples and estimator); quads are tested in float64 there, float32 here
    torch.testing.assert_close(fast.image, slow.image, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(fast.albedo, slow.albedo)
    torch.testing.assert_close(fast.normal, slow.normal)
    torch.testing.assert_close(fast.emission, slow.emission)
    for key in ("zero_contribution_fraction", "mean_path_length"):
        assert fast.stats[key] == pytest.approx(slow.stats[key], abs=2e-3)


@pytest.mark.slow
@pytest.mark.parametrize("strategy", ["mis", "nee", "bsdf"])
def test_a_frozen_guide_gives_the_same_image_on_both_cores(strategy):
    """The kernel's guide lookups (cells, patch maps, sampling, pdf in both MIS weights)
    are QGuide's: with the same frozen guide both cores trace the same paths."""
    import copy

    from rendering.guiding.qlearning import QGuide

    scene = builtin_scene("cornell-box")
    guide = QGuide.for_scene(scene)
    settings = RenderSettings(width=24, height=16, spp=8, strategy=strategy, core="torch")
    train_guide(scene, settings, guide, 16)
    slow = render(scene, settings, guide=copy.deepcopy(guide))
    fast = render(scene, RenderSettings(**{**settings.__dict__, "core": "numba"}), guide=copy.deepcopy(guide))
    assert fast.stats["core"] == "numba" and slow.stats["core"] == "torch"
    torch.testing.assert_close(fast.image, slow.image, atol=1e-5, rtol=1e-5)
    assert fast.stats["zero_contribution_fraction"] == pytest.approx(
        slow.stats["zero_contribution_fraction"], abs=2e-3
    )


@pytest.mark.slow
def test_a_guide_learns_on_the_compiled_core():
    from rendering.guiding.qlearning import QGuide

    scene = builtin_scene("cornell-box")
    learnt = {}
    for core in ("numba", "torch"):
        guide = QGuide.for_scene(scene)
        train_guide(scene, RenderSettings(width=32, height=32, core=core), guide, 8)
        learnt[core] = guide.stats()
    # the compiled core applies its records after each call, the torch core after each bounce,
    # so the paths (and the cells they reach) differ a little, not the amount learnt
    assert learnt["numba"]["cells"] == pytest.approx(learnt["torch"]["cells"], rel=0.05)
    assert learnt["numba"]["visits"] == pytest.approx(learnt["torch"]["visits"], rel=0.05)
    with pytest.raises(ValueError, match="core='gpu'"):
        RenderSettings(core="gpu")


def _packed_quads(p0, u, v) -> dict:
    t = lambda a: torch.tensor(a, dtype=torch.float64)  # noqa: E731
    none = torch.zeros(0, 3, dtype=torch.float64)
    return {
        "quad_p0": t(p0),
        "quad_u": t(u),
        "quad_v": t(v),
        "sphere_center": none,
        "sphere_radius": torch.zeros(0, dtype=torch.float64),
        "scale": 1.0,
    }


@pytest.mark.slow
def test_bvh_of_coincident_and_of_many_quads_builds_without_recursion():
    """1000 coincident quads are one leaf (splitting them off one by one recursed once per
    quad); 1e5 random quads build in seconds, no deeper than the walk's stack allows."""
    import time

    from rendering.scene.bvh import MAX_DEPTH

    n = 1000
    same = build_bvh(
        _packed_quads(np.zeros((n, 3)), np.tile([1.0, 0, 0], (n, 1)), np.tile([0, 1.0, 0], (n, 1)))
    )
    assert same.num_nodes == 1 and sorted(same.order.tolist()) == list(range(n))
    g = np.random.default_rng(0)
    n = 100_000
    t0 = time.perf_counter()
    many = build_bvh(
        _packed_quads(g.uniform(-1, 1, (n, 3)), g.normal(0, 0.01, (n, 3)), g.normal(0, 0.01, (n, 3)))
    )
    assert time.perf_counter() - t0 < 30
    assert sorted(many.order.tolist()) == list(range(n)) and many.depth() <= MAX_DEPTH + 1


def test_stage_profile_measures_the_render_paths():
    """The profile times the same paths a render traces (its segments per sample are the
    render's) and reports every stage and microbenchmark as a positive time."""
    from rendering.bench.tracer import stage_profile

    profile = stage_profile("cornell-box", size=32, spp=4, repeats=1)
    result = render(builtin_scene("cornell-box"), RenderSettings(width=32, height=32, spp=4, max_depth=7))
    assert profile["threads"] == 1
    assert profile["segments_per_sample"] > 0.5
    assert all(v > 0 for v in profile["ns_per_sample"].values())
    assert all(v > 0 for v in profile["microbenchmarks_ns"].values())
    assert set(profile["stages_ns_per_sample"]) == {"camera_first_hit", "bounces", "nee"}
    assert abs(profile["segments_per_sample"] - result.stats["mean_path_length"]) < 0.15
