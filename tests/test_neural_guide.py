"""The neural guide: an mcnn path net trained on the Q-guide's records (rendering.guiding.neural)."""

import copy
import math

import pytest
import torch

from rendering import RenderSettings, builtin_scene, make_guide, render
from rendering.guiding.neural import NeuralGuide
from rendering.guiding.options import NeuralOptions

SMALL = {"hidden": 32, "paths": 512, "steps": 40, "warm_steps": 10}


def trained(scene_name="door", spp=16, size=16, **options):
    scene = builtin_scene(scene_name)
    guide = make_guide("neural", scene, {**SMALL, **options})
    result = render(scene, RenderSettings(width=size, height=size, spp=spp, seed=2), guide=guide)
    return scene, guide, result


@pytest.mark.slow
def test_the_net_learns_the_tables_and_is_sparse_from_scratch():
    """Every build trains the net on the cells' table distributions: the weighted KL from
    the tables falls below that of the uniform distribution it starts near, its layers are
    Sobol'-walk path layers (fewer weights than dense), and the render's JSON says so."""
    scene, guide, result = trained()
    stats = result.stats["guiding"]
    assert stats["method"] == "neural" and len(stats["training"]) >= 3
    assert 0 < stats["net_density"] < 1 and stats["net_parameters"] > 0
    assert stats["training_seconds"] > 0 and all(h["seconds"] > 0 for h in stats["training"])
    rows = guide.slots
    table = guide._table_probabilities()[rows]
    visits = guide.visits[rows].sum(1)
    w = visits / (visits + 16)
    w = w / w.sum()
    with torch.no_grad():
        net = torch.softmax(guide.net(guide.features(guide.keys)).double(), 1)

    def kl(q):
        return float((w * (table * (table.clamp(min=1e-30).log() - q.log())).sum(1)).sum())

    uniform = torch.full_like(table, 1 / guide.n)
    assert kl(net) < 0.5 * kl(uniform)


@pytest.mark.slow
def test_patches_are_shrunk_towards_the_nets_prediction():
    """q_k = (v_k Q_k + v0 prior_k) / (v_k + v0) with prior_k = N_k pi Qbar / C_k (the net's
    share of the cell's energy) where the net has seen the cell; P ~ q_k C_k."""
    scene, guide, _ = trained(prior_visits=6.0)
    rows = guide.slots
    mean = guide.cell_means()[rows]
    prior = guide._net_probs * (math.pi / guide.cos_integral) * mean
    v, q = guide.visits[rows], guide.Q[rows]
    shrunk = (v * q + 6.0 * prior) / (v + 6.0) * guide.cos_integral
    expected = shrunk / shrunk.sum(1, keepdim=True)
    lit = mean[:, 0] > 0
    torch.testing.assert_close(guide.P[rows][lit], expected[lit], atol=2e-7, rtol=0)  # float32 table
    torch.testing.assert_close(guide.P.sum(1), torch.ones(guide.P.shape[0], dtype=torch.float64))
    # the prior carries the cell's energy: sum_k prior_k C_k = pi Qbar, as the flat cell mean's
    torch.testing.assert_close((prior * guide.cos_integral).sum(1, keepdim=True), math.pi * mean)


@pytest.mark.slow
def test_the_same_seed_gives_the_same_guide_and_image():
    _, a, ra = trained()
    _, b, rb = trained()
    assert torch.equal(a.P, b.P) and torch.equal(ra.image, rb.image)
    _, c, _ = trained(seed=1)
    assert not torch.equal(a._net_probs, c._net_probs)


@pytest.mark.slow
def test_a_frozen_neural_guide_renders_the_same_image_on_both_cores():
    """It samples through the Q-guide's tables: the compiled core and the torch core
    trace the same paths with it."""
    scene, guide, _ = trained()
    guide.learning = False
    settings = RenderSettings(width=16, height=12, spp=8, seed=4)
    fast = render(scene, settings, guide=copy.deepcopy(guide))
    slow = render(scene, RenderSettings(**{**settings.__dict__, "core": "torch"}), guide=copy.deepcopy(guide))
    assert fast.stats["core"] == "numba" and slow.stats["core"] == "torch"
    torch.testing.assert_close(fast.image, slow.image, atol=1e-5, rtol=1e-5)


@pytest.mark.slow
def test_neural_guiding_is_unbiased_in_the_furnace():
    """Radiance Le / (1 - rho) = 2 everywhere in the furnace, whatever the guide samples."""
    scene = builtin_scene("furnace")
    guide = make_guide("neural", scene, SMALL)
    result = render(scene, RenderSettings(width=8, height=8, spp=256, max_depth=40, rr_depth=50), guide=guide)
    assert float(result.image.mean()) == pytest.approx(2.0, rel=0.01)


@pytest.mark.slow
def test_neural_guide_on_a_glossy_scene_matches_unguided():
    """The guide is off at glossy vertices and mixed with cosine sampling elsewhere: on
    door-glossy its image has the unguided image's mean (noise at 1024 spp: about 1 %)."""
    scene = builtin_scene("door-glossy")
    settings = RenderSettings(width=16, height=16, spp=1024, seed=3)
    plain = render(scene, settings)
    guided = render(scene, settings, guide=make_guide("neural", scene, SMALL))
    assert float(guided.image.mean()) == pytest.approx(float(plain.image.mean()), rel=0.03)


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("hidden", 0, "hidden=0"),
        ("layers", 1.5, "layers=1.5"),
        ("frequencies", 40, "frequencies=40"),
        ("learning_rate", -1.0, "learning_rate=-1.0"),
        ("prior_visits", float("nan"), "prior_visits=nan"),
        ("beta", 0.0, "beta=0.0"),
    ],
)
def test_bad_options_are_refused_naming_the_value(field, value, match):
    with pytest.raises(ValueError, match=match):
        make_guide("neural", builtin_scene("cornell-box"), {field: value})


@pytest.mark.slow
def test_cli_renders_with_the_neural_guide_and_records_its_options(tmp_path):
    import dataclasses
    import json

    from rendering.cli import main

    out = tmp_path / "n.exr"
    base = ["render", "--scene", "door", "--width", "8", "--height", "8", "--spp", "8", "--no-progress"]
    assert (
        main([*base, "--guiding", "neural", "--guide-hidden", "16", "--guide-steps", "5", "--out", str(out)])
        == 0
    )
    recorded = json.loads(out.with_suffix(".json").read_text())["guiding"]
    expected = dataclasses.asdict(NeuralOptions(hidden=16, steps=5))
    expected["cell_size"] = recorded["options"]["cell_size"]
    assert recorded["options"] == expected and recorded["net_sizes"][1] == 16
    assert math.isfinite(recorded["training_seconds"])
    assert isinstance(make_guide("neural", builtin_scene("door")), NeuralGuide)
