"""The Mitsuba 3 export of our scenes renders what we render (skipped without mitsuba).

An independent renderer's image of every exported scene is compared with ours: a
mismatch in geometry, orientation, one-sidedness, camera or depth convention shows as
a difference far above the two images' noise (the door scene was 46 % too dark in
Mitsuba before its diffuse surfaces were made two-sided, as ours are).
"""

import numpy as np
import pytest

from rendering.bench import mitsuba_peer
from rendering.driver import RenderSettings, render
from rendering.scene.builtin import builtin_scene

pytestmark = pytest.mark.skipif(not mitsuba_peer.available(), reason="mitsuba (LLVM variant) not installed")


@pytest.mark.parametrize("name", ["cornell-box", "door", "window"])
def test_exported_scene_matches_our_render(name):
    scene = builtin_scene(name)
    size, spp = 16, 1024
    ours = render(scene, RenderSettings(width=size, height=size, spp=spp, max_depth=5, seed=3)).image.numpy()
    theirs, seconds, taken, _ = mitsuba_peer.render_scene(scene, size, spp, 5, seed=3)
    assert taken == spp and seconds > 0
    # whole-image means within 3 % (their noise at 1024 spp x 256 pixels: about 0.5 %)
    assert abs(theirs.mean() / ours.mean() - 1) < 0.03
    # and pixel by pixel, on 2x2-pooled images (4096 samples per pooled pixel)
    pool = lambda x: x.reshape(size // 2, 2, size // 2, 2, 3).mean(axis=(1, 3))  # noqa: E731
    a, b = pool(ours), pool(theirs)
    assert np.mean(np.abs(a - b)) < 0.1 * np.mean(a) + 1e-4


def test_unknown_sampler_is_refused():
    with pytest.raises(ValueError, match="sampler='sobol'"):
        mitsuba_peer.scene_dict(builtin_scene("cornell-box"), 8, 4, 5, sampler="sobol")


def test_sampler_comparison_rows_and_summary():
    from rendering.bench.samplers import OURS, sampler_comparison

    rows, summary = sampler_comparison(
        ("cornell-box",), size=16, spps=(4, 16), reference_spp=64, budgets=(0.5,)
    )
    names = {r["renderer"] for r in rows}
    assert set(OURS) <= names and {f"mitsuba {s}" for s in mitsuba_peer.SAMPLERS} <= names
    assert all(r["rmse"] >= 0 and r["seconds"] > 0 for r in rows)
    entry = summary["cornell-box"]
    assert entry["mitsuba_best_at_budget"]["0.5"].startswith("mitsuba ")
    assert set(entry["sobol_over_mitsuba_equal_spp"]["mitsuba independent"]) == {"4", "16"}
