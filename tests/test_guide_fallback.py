"""Within a time budget a guide has to pay: an unguided probe, the efficiency test
(``driver._pays``), and the unguided final iteration where the guide does not pay."""

import json

import numpy as np
import torch

from mcnn.distributed import current_world
from rendering import driver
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


def test_a_guide_pays_when_variance_times_seconds_per_pass_is_below_the_probes():
    rng = np.random.default_rng(0)
    pixels, mean = 4096, 1.0
    probe = _iteration(mean + 1.0 * rng.standard_normal((2, pixels)), kernel_seconds=2.0)  # 1 s a pass
    # the guide halves the variance: it pays at 1.6x the time per pass, not at 2.5x
    cheap = _iteration(mean + 0.5**0.5 * rng.standard_normal((4, pixels)), kernel_seconds=4 * 1.6)
    dear = _iteration(mean + 0.5**0.5 * rng.standard_normal((4, pixels)), kernel_seconds=4 * 2.5)
    world = current_world()
    assert driver._pays([probe, cheap], world) and not driver._pays([probe, dear], world)
    # relative variance, relMSE's weighting: a guide that quiets the bright half of the image
    # and makes the dark half 3x noisier does not pay, though its absolute variance is lower
    level = np.where(np.arange(pixels) < pixels // 2, 10.0, 0.1)
    probe = _iteration(level * (1 + 0.3 * rng.standard_normal((2, pixels))), kernel_seconds=2.0)
    noise = np.where(level > 1, 0.1, 0.9)
    skewed = _iteration(level * (1 + noise * rng.standard_normal((4, pixels))), kernel_seconds=4.0)
    assert driver._sample_variance(skewed).mean() < driver._sample_variance(probe).mean() / 4
    assert not driver._pays([probe, skewed], world)


def _budget_render(monkeypatch, pays: bool, budget: float = 0.6):
    scene = builtin_scene("door")
    calls = []

    def verdict(iterations, world):
        calls.append(len(iterations))
        return pays

    monkeypatch.setattr(driver, "_pays", verdict)
    guide = SDTreeGuide.for_scene(scene)
    r = render(scene, RenderSettings(width=16, height=16), guide=guide, time_budget=budget)
    return r, guide, calls


def test_a_guide_that_does_not_pay_hands_the_rest_of_the_budget_to_unguided_tracing(monkeypatch):
    r, guide, calls = _budget_render(monkeypatch, pays=False)
    its = r.stats["iterations"]
    # the probe, the training iterations (never judged), the frozen guide's first 2 passes
    # (judged, once), then the final iteration, unguided, with the rest of the budget
    assert calls == [len(its) - 1] and len(its) >= 5
    assert [it["guided"] for it in its] == [False] + [True] * (len(its) - 2) + [False]
    assert [it["passes"] for it in its[:-2]] == [2 << max(k - 1, 0) for k in range(len(its) - 2)]
    assert its[-2]["passes"] == 2 and its[-1]["passes"] > 8 and r.stats["guided_final"] is False
    assert guide.learning and r.stats["seconds"] < 0.6 + 0.4
    assert all(it["kernel_seconds"] <= it["seconds"] for it in its)
    # unbiased: the image agrees with an unguided render of many samples
    reference = render(builtin_scene("door"), RenderSettings(width=16, height=16, spp=4096, seed=3)).image
    assert abs(float(r.image.mean() / reference.mean()) - 1) < 0.05


def test_a_guide_that_pays_samples_to_the_end(monkeypatch):
    r, guide, calls = _budget_render(monkeypatch, pays=True)
    its = r.stats["iterations"]
    assert calls == [len(its) - 1] and not its[0]["guided"] and all(it["guided"] for it in its[1:])
    assert its[-2]["passes"] == 2 and r.stats["guided_final"] is True


def test_the_fallback_needs_a_time_budget_and_can_be_turned_off(monkeypatch, tmp_path):
    monkeypatch.setattr(driver, "_pays", lambda iterations, world: False)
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
