"""Within a time budget a guide has to pay: an unguided probe, the efficiency test
(``schedule.pays``), and the unguided final iteration where the guide does not pay."""

import json

import numpy as np
import pytest
import torch

from mcnn.distributed import current_world
from rendering import schedule
from rendering.cli import main
from rendering.driver import RenderSettings, render
from rendering.guiding import make_guide
from rendering.guiding.sdtree import SDTreeGuide
from rendering.scene.builtin import builtin_scene


def _iteration(samples: np.ndarray, kernel_seconds: float) -> dict:
    """An iteration's film sums from ``samples`` (passes, pixels) of grey radiance."""
    x = torch.from_numpy(samples)
    return {
        "L": x.sum(0)[:, None].expand(-1, 3).clone(),
        "L2": (x * x).sum(0),
        "passes": samples.shape[0],
        "kernel_seconds": kernel_seconds,
        "guided": True,
    }


def test_a_guide_pays_when_variance_times_seconds_per_pass_is_below_unguided_tracings():
    rng = np.random.default_rng(0)
    pixels, mean, world = 4096, 1.0, current_world()
    weighting = [_iteration(mean + 0.1 * rng.standard_normal((8, pixels)), 1.0)]
    probe = _iteration(mean + 1.0 * rng.standard_normal((2, pixels)), kernel_seconds=2.0)  # 1 s a pass
    unguided = _iteration(mean + 1.0 * rng.standard_normal((4, pixels)), kernel_seconds=4.0)
    # the guide halves the variance: it pays at 1.6x the time per pass, not at 2.5x
    cheap = _iteration(mean + 0.5**0.5 * rng.standard_normal((4, pixels)), kernel_seconds=4 * 1.6)
    dear = _iteration(mean + 0.5**0.5 * rng.standard_normal((4, pixels)), kernel_seconds=4 * 2.5)
    assert schedule.pays(cheap, [probe, unguided], weighting, world)
    assert not schedule.pays(dear, [probe, unguided], weighting, world)
    # relative variance, relMSE's weighting: a guide that quiets the bright half of the image
    # and makes the dark half 3x noisier does not pay, though its absolute variance is lower
    level = np.where(np.arange(pixels) < pixels // 2, 10.0, 0.1)
    weighting = [_iteration(level * (1 + 0.01 * rng.standard_normal((8, pixels))), 1.0)]
    probe = _iteration(level * (1 + 0.3 * rng.standard_normal((2, pixels))), kernel_seconds=2.0)
    noise = np.where(level > 1, 0.1, 0.9)
    skewed = _iteration(level * (1 + noise * rng.standard_normal((4, pixels))), kernel_seconds=4.0)
    assert schedule.sample_variance(skewed).mean() < schedule.sample_variance(probe).mean() / 4
    assert not schedule.pays(skewed, [probe], weighting, world)


def _budget_render(monkeypatch, pays: bool, budget: float = 0.6):
    scene = builtin_scene("door")
    calls = []

    def verdict(guided, unguided, weighting, world):
        calls.append((guided, unguided, weighting))
        return pays

    monkeypatch.setattr(schedule, "pays", verdict)
    guide = SDTreeGuide.for_scene(scene)
    r = render(scene, RenderSettings(width=16, height=16), guide=guide, time_budget=budget)
    return r, guide, calls


def _check_duel(its, calls):
    """The probe, the training iterations (never judged), the duel's two iterations (judged
    once: the guided one against the probe and the duel's unguided passes, weighted by the
    training iterations), then the final one."""
    assert len(calls) == 1 and len(its) >= 5
    guided, unguided, weighting = calls[0]
    assert unguided[0]["passes"] == 2 and not unguided[0]["guided"] and len(weighting) == len(its) - 4
    duel = its[-3:-1]
    assert [it["guided"] for it in its[:-1]] == [False] + [True] * (len(its) - 4) + [True, False]
    assert duel[0]["passes"] == duel[1]["passes"] == guided["passes"] == unguided[1]["passes"]
    assert 2 <= duel[0]["passes"] <= schedule.DUEL_ROUNDS
    assert [it["passes"] for it in its[:-3]] == [2 << max(k - 1, 0) for k in range(len(its) - 3)]


@pytest.mark.slow
def test_a_guide_that_does_not_pay_hands_the_rest_of_the_budget_to_unguided_tracing(monkeypatch):
    r, guide, calls = _budget_render(monkeypatch, pays=False)
    its = r.stats["iterations"]
    _check_duel(its, calls)
    assert not its[-1]["guided"] and its[-1]["passes"] > 8 and r.stats["guided_final"] is False
    assert guide.learning and r.stats["seconds"] < 0.6 + 0.4
    assert all(it["kernel_seconds"] <= it["seconds"] for it in its)
    assert abs(sum(it["seconds"] for it in its) - r.stats["seconds"]) < 0.05
    assert r.stats["spp"] == sum(it["passes"] for it in its)
    # unbiased: the image agrees with an unguided render of many samples
    reference = render(builtin_scene("door"), RenderSettings(width=16, height=16, spp=4096, seed=3)).image
    assert abs(float(r.image.mean() / reference.mean()) - 1) < 0.05


@pytest.mark.slow
def test_a_guide_that_pays_samples_to_the_end(monkeypatch):
    r, guide, calls = _budget_render(monkeypatch, pays=True)
    its = r.stats["iterations"]
    _check_duel(its, calls)
    assert its[-1]["guided"] and r.stats["guided_final"] is True


@pytest.mark.slow
def test_the_fallback_needs_a_time_budget_and_can_be_turned_off(monkeypatch, tmp_path):
    monkeypatch.setattr(schedule, "pays", lambda *args: False)
    scene = builtin_scene("door")
    fixed = render(scene, RenderSettings(width=8, height=8, spp=16), guide=make_guide("q-learning", scene))
    assert all(it["guided"] for it in fixed.stats["iterations"]) and fixed.stats["guided_final"]
    assert render(scene, RenderSettings(width=8, height=8, spp=4)).stats["guided_final"] is None
    base = ["render", "--scene", "door", "--width", "8", "--height", "8", "--guiding", "q-learning"]
    base += ["--time-budget", "0.4", "--no-progress"]
    for flags, name in (([], "on"), (["--no-guide-fallback"], "off")):
        assert main([*base, *flags, "--out", str(tmp_path / f"{name}.exr")]) == 0
    on, off = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("on", "off"))
    assert not on["iterations"][0]["guided"] and on["guided_final"] is False
    assert all(it["guided"] for it in off["iterations"]) and off["guided_final"] is True


@pytest.mark.slow
def test_a_budget_too_short_to_train_still_renders_an_image():
    scene = builtin_scene("door")
    r = render(
        scene, RenderSettings(width=32, height=32), guide=make_guide("sd-tree", scene), time_budget=1e-3
    )
    its = r.stats["iterations"]
    assert not its[0]["guided"] and r.stats["spp"] == sum(it["passes"] for it in its) >= 2
    assert torch.isfinite(r.image).all() and r.image.mean() > 0


def _timed(samples: np.ndarray, seconds: float, guided: bool = True) -> dict:
    it = _iteration(samples, kernel_seconds=seconds)
    it["seconds"], it["guided"] = seconds, guided
    return it


def test_training_stops_at_its_balance_with_rendering():
    """Mueller et al.'s balance (``schedule.balanced``): V^_k = V_k B_k / (budget left at the
    start of k). Budget 100 s, a probe of 2 s, an iteration of 8 passes in 16 s: the next
    one (16 passes, 32 s) keeps training going where it halves the variance per pass, and
    stops it where it cuts it by 5 % only (its start leaves 82 s, not 98: V^ rises); the
    unguided probe and one-pass iterations are not counted; a budget of 1000 s makes the
    same 5 % worth its time."""
    rng = np.random.default_rng(1)
    pixels, world = 4096, current_world()

    def noisy(passes, variance):
        return 1.0 + variance**0.5 * rng.standard_normal((passes, pixels))

    probe = _timed(noisy(2, 1.0), 2.0, guided=False)
    first = _timed(noisy(8, 0.6), 16.0)
    assert not schedule.balanced([probe, first], 100.0, world)  # one counted iteration: no verdict
    assert not schedule.balanced([probe, first, _timed(noisy(16, 0.3), 32.0)], 100.0, world)
    slower = _timed(noisy(16, 0.6 * 0.95), 32.0)
    assert schedule.balanced([probe, first, slower], 100.0, world)
    assert not schedule.balanced([probe, _timed(noisy(1, 0.6), 2.0), slower], 100.0, world)
    assert not schedule.balanced([probe, first, slower], 1000.0, world)


@pytest.mark.slow
def test_balance_ends_training_before_half_the_budget(monkeypatch, tmp_path):
    """render(balance=True) within a time budget stops training at the first iteration
    ``schedule.balanced`` says has stopped paying (here: the second, as if it had), then duels and
    renders as before; without it training runs to half the budget."""
    scene = builtin_scene("door")
    seen = []

    def balanced(iterations, time_budget, world):
        seen.append(len(iterations))
        return sum(it["guided"] for it in iterations) >= 2

    monkeypatch.setattr(schedule, "balanced", balanced)
    settings = RenderSettings(width=16, height=16)
    # (2 s: half of it is far more than the two training iterations take, even on a loaded machine)
    on = render(scene, settings, guide=make_guide("q-learning", scene), time_budget=2.0, balance=True)
    its = on.stats["iterations"]
    assert [it["guided"] for it in its[:3]] == [False, True, True] and len(its) == 6  # + duel + final
    assert seen and on.stats["spp"] == sum(it["passes"] for it in its)
    off = render(scene, settings, guide=make_guide("q-learning", scene), time_budget=1.0)
    assert len(off.stats["iterations"]) > 6
    base = ["render", "--scene", "door", "--width", "8", "--height", "8", "--guiding", "q-learning"]
    assert (
        main(
            [
                *base,
                "--time-budget",
                "0.4",
                "--no-progress",
                "--guide-balance",
                "--out",
                str(tmp_path / "b.exr"),
            ]
        )
        == 0
    )
    assert json.loads((tmp_path / "b.json").read_text())["guided_final"] is not None
