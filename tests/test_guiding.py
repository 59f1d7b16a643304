import math

import numpy as np
import pytest
import torch
from scipy import stats

from rendering.driver import RenderSettings, render
from rendering.guiding.qlearning import QGuide, cosine_from_square, hemisphere_to_square, square_to_hemisphere
from rendering.image import rel_mse
from rendering.scene.builtin import builtin_scene


def _trained_guide(spp=16, **kw):
    guide = QGuide(cell_size=0.25, **kw)
    render(builtin_scene("cornell-box"), RenderSettings(width=8, height=8, spp=spp), guide=guide)
    return guide


def _hemisphere_grid(m=256):
    """Midpoints of an m x 2m grid in (cos theta, phi): each carries dw = 2 pi / (2 m^2)."""
    z = ((torch.arange(m, dtype=torch.float64) + 0.5) / m).repeat_interleave(2 * m)
    phi = ((torch.arange(2 * m, dtype=torch.float64) + 0.5) / (2 * m) * 2 * math.pi).repeat(m)
    r = torch.sqrt(1 - z * z)
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], 1), 2 * math.pi / (2 * m * m)


def test_square_map_is_an_area_preserving_bijection():
    g = torch.Generator().manual_seed(0)
    uv = torch.rand(20000, 2, generator=g, dtype=torch.float64)
    w = square_to_hemisphere(uv)
    torch.testing.assert_close(torch.linalg.norm(w, dim=1), torch.ones(len(w), dtype=torch.float64))
    assert (w[:, 2] >= 0).all()
    torch.testing.assert_close(hemisphere_to_square(w), uv, atol=1e-9, rtol=0)
    # uniform on the square -> uniform on the hemisphere: E[cos] = 1/2, E[cos^2] = 1/3
    assert abs(float(w[:, 2].mean()) - 0.5) < 0.01 and abs(float((w[:, 2] ** 2).mean()) - 1 / 3) < 0.01
    # the pole, the rim and the square's corners and centre map without NaN
    edge = torch.tensor([[0.5, 0.5], [0, 0], [1, 1], [0, 1], [1, 0], [0.5, 0], [0, 0.5]], dtype=torch.float64)
    assert torch.isfinite(square_to_hemisphere(edge)).all()
    assert torch.isfinite(
        hemisphere_to_square(torch.tensor([[0, 0, 1.0], [1, 0, 0], [0, -1, 0]], dtype=torch.float64))
    ).all()


def test_cosine_from_square_is_cosine_weighted_and_knows_its_patch():
    """Concentric disk + Malley: pdf z / pi (chi-square over the guide's equal-area
    patches, where patch k holds the probability C_k / pi); the square point it returns is
    the one the equal-area map takes to the direction (no inverse map needed); the
    compiled twin gives the same numbers."""
    from rendering.guiding import qlearning_numba as qk

    guide = QGuide(cell_size=1.0)
    n = 200000
    uv = torch.rand(n, 2, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    local, square = cosine_from_square(uv)
    torch.testing.assert_close(torch.linalg.norm(local, dim=1), torch.ones(n, dtype=torch.float64))
    torch.testing.assert_close(square_to_hemisphere(square), local, atol=1e-9, rtol=0)
    torch.testing.assert_close(hemisphere_to_square(local), square, atol=1e-9, rtol=0)
    counts = torch.bincount(guide.patch_of_square(square), minlength=guide.n).double()
    assert (guide.patch_of_square(square) == guide.patch_of(local)).float().mean() > 0.9999
    expected = (guide.cos_integral / math.pi * n).numpy()
    assert stats.chisquare(counts.numpy(), expected * counts.sum().item() / expected.sum()).pvalue > 1e-3
    # the square's centre, corners and edge midpoints stay finite
    edge = torch.tensor([[0.5, 0.5], [0, 0], [1, 1], [0, 1], [1, 0], [0.5, 0], [0, 0.5]], dtype=torch.float64)
    assert all(torch.isfinite(t).all() for t in cosine_from_square(edge))
    for (u, v), w, sq in zip(uv[:50].tolist(), local[:50].tolist(), square[:50].tolist()):
        x, y, z, su, sv = qk.cosine_from_square(u, v)
        assert np.allclose([x, y, z, su, sv], [*w, *sq], rtol=0, atol=1e-12)
        assert qk.patch_of_square(su, sv, guide.rows, guide.cols) == int(
            guide.patch_of_square(torch.tensor([sq]))
        )


def test_patches_have_equal_solid_angle_and_cos_integrals_sum_to_pi():
    guide = QGuide(cell_size=1.0)
    local, dw = _hemisphere_grid(512)
    area = torch.bincount(guide.patch_of(local), minlength=guide.n).double() * dw
    torch.testing.assert_close(
        area, torch.full((guide.n,), 2 * math.pi / guide.n, dtype=torch.float64), atol=2e-3, rtol=0
    )
    assert abs(float(guide.cos_integral.sum()) - math.pi) < 1e-3
    # a direction sampled inside patch k lies in patch k
    cell = torch.full((4096,), -1, dtype=torch.int64)
    u = torch.rand(4096, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    k = torch.floor(u[:, 0] * guide.n).long()
    assert (guide.patch_of(guide.sample_local(cell, u)) == k).float().mean() > 0.999


@pytest.mark.slow
@pytest.mark.parametrize("product", [False, True])
def test_guide_pdf_integrates_to_one_and_matches_samples(product):
    """P_k ~ q_k, or with product=True ~ q_k C_k (times the patch's cosine integral), where
    q_k = (v_k Q_k + v0 mean) / (v_k + v0) is Q shrunk towards its visit-weighted mean."""
    guide = _trained_guide(spp=64, product=product)  # enough visits for a peaked distribution
    cell = torch.tensor([int(guide.visits.sum(1).argmax())])
    assert guide.P[cell[0]].max() > 2 / guide.n  # a learned, non-uniform distribution
    local, dw = _hemisphere_grid(512)  # a grid in (cos theta, phi), independent of the patch map
    assert abs(float(guide.pdf(cell.expand(len(local)), local).sum() * dw) - 1) < 1e-4
    n = 100000
    w, p = guide.sample(
        cell.expand(n), torch.rand(n, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    )
    counts = torch.bincount(guide.patch_of(w), minlength=guide.n).double()
    probs = guide.P[cell[0]]
    Q, v, v0 = guide.Q[cell[0]], guide.visits[cell[0]], guide.prior_visits
    q = (v * Q + v0 * (Q * v).sum() / v.sum()) / (v + v0) * (guide.cos_integral if product else 1)
    torch.testing.assert_close(probs, q / q.sum())
    keep = probs * n > 5
    expected = probs[keep] * n
    chi2 = stats.chisquare(counts[keep].numpy(), (expected * counts[keep].sum() / expected.sum()).numpy())
    assert chi2.pvalue > 1e-3 and (p > 0).all() and int(counts[~keep].sum()) < 0.01 * n


def test_guide_empty_and_unknown_cells_are_uniform_and_never_zero():
    guide = QGuide(cell_size=1.0)
    cell = guide.cells(
        torch.zeros(3, 3, dtype=torch.float64), torch.tensor([[0, 0, 1.0]] * 3, dtype=torch.float64)
    )
    local = torch.tensor([[0, 0, 1.0], [1, 0, 1e-9], [0.6, 0, 0.8]], dtype=torch.float64)
    uniform = torch.full((3,), 1 / (2 * math.pi), dtype=torch.float64)
    torch.testing.assert_close(guide.pdf(cell, local), uniform)
    assert guide.stats()["cells"] == 1
    # a frozen guide does not allocate: unseen cells are -1 and sampled uniformly
    guide.learning = False
    far = guide.cells(
        torch.full((3, 3), 5.0, dtype=torch.float64), torch.tensor([[0, 0, 1.0]] * 3, dtype=torch.float64)
    )
    assert (far == -1).all() and guide.stats()["cells"] == 1
    torch.testing.assert_close(guide.pdf(far, local), uniform)
    assert torch.isfinite(guide.sample(far, torch.rand(3, 3, dtype=torch.float64))[0]).all()
    guide.update(far, torch.zeros(3, dtype=torch.int64), torch.ones(3, dtype=torch.float64))  # ignored
    assert float(guide.Q.abs().sum()) == 0


@pytest.mark.slow
def test_guide_zero_and_extreme_q_values():
    guide = _trained_guide()
    for value in (0.0, 1e-300, 1e300):
        guide.Q[:] = value
        guide._refresh()
        local, dw = _hemisphere_grid(64)
        pdf = guide.pdf(torch.zeros(len(local), dtype=torch.int64), local)
        assert torch.isfinite(pdf).all() and (pdf > 0).all()
        assert abs(float(pdf.sum() * dw) - 1) < 1e-3
    with pytest.raises(RuntimeError, match="non-finite"):
        guide.update(torch.tensor([0]), torch.tensor([0]), torch.tensor([float("nan")], dtype=torch.float64))


@pytest.mark.slow
@pytest.mark.parametrize("constant_alpha", [None, 0.3])
def test_update_is_the_running_mean_of_each_patchs_targets(constant_alpha):
    # records hitting some patches many times, others once, and unknown cells (-1):
    # against the closed form per patch, (Q v + sum t) / (v + c) or (1 - a) Q + a mean(t)
    guide = _trained_guide(constant_alpha=constant_alpha)
    g = torch.Generator().manual_seed(3)
    cells = guide.Q.shape[0]
    cell = torch.randint(-1, cells, (5000,), generator=g)
    patch = torch.randint(0, 8, (5000,), generator=g)  # 8 of the 128 patches: many repeats
    target = torch.rand(5000, generator=g, dtype=torch.float64) * 10.0 ** torch.randint(
        -30, 31, (5000,), generator=g
    )
    q0, v0 = guide.Q.clone(), guide.visits.clone()
    guide.update(cell, patch, target)
    expected_q, expected_v = q0.clone(), v0.clone()
    kept = cell >= 0
    for c, k in {(int(c), int(k)) for c, k in zip(cell[kept], patch[kept])}:
        t = target[kept & (cell == c) & (patch == k)]
        if constant_alpha is None:
            expected_q[c, k] = (q0[c, k] * v0[c, k] + t.sum()) / (v0[c, k] + len(t))
        else:
            expected_q[c, k] = (1 - constant_alpha) * q0[c, k] + constant_alpha * t.mean()
        expected_v[c, k] = v0[c, k] + len(t)
    torch.testing.assert_close(guide.Q, expected_q, rtol=1e-12, atol=0)
    torch.testing.assert_close(guide.visits, expected_v, rtol=0, atol=0)
    # a non-finite target anywhere leaves Q and the visits as they were
    q1, v1 = guide.Q.clone(), guide.visits.clone()
    target[4000] = float("inf")
    cell[4000] = 0
    with pytest.raises(RuntimeError, match="non-finite"):
        guide.update(cell, patch, target)
    assert torch.equal(guide.Q, q1) and torch.equal(guide.visits, v1)


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"cell_size": 0}, "cell_size"),
        ({"cell_size": float("nan")}, "cell_size"),
        ({"cell_size": 1, "beta": 0}, "beta"),
        ({"cell_size": 1, "rows": 0}, "rows"),
        ({"cell_size": 1, "constant_alpha": 2}, "constant_alpha"),
        ({"cell_size": 1, "prior_visits": -1}, "prior_visits"),
    ],
)
def test_bad_guide_parameters(kw, match):
    with pytest.raises(ValueError, match=match):
        QGuide(**kw)


@pytest.mark.slow
@pytest.mark.parametrize("core, bound, low", [("torch", 0.15, 0.9), ("numba", 0.2, 0.85)])
def test_guide_q_converges_in_the_furnace(core, bound, low):
    """Every face emits Le = 1 with albedo 0.5: incident radiance 2, of which NEE finds
    the direct Le = 1, so the reflected part Q learns is 1 everywhere. The running mean
    approaches it from below (its early targets bootstrap from a Q still near 0). The
    torch core updates Q after every bounce of a wavefront, the compiled core after
    every 8 passes, so its bootstrapped targets lag more (hence its bounds: measured
    0.17 mean error and a mean of 0.88 at 256 spp, against 0.13 and 0.95)."""
    errors, means = [], []
    for spp in (32, 256):
        guide = QGuide(cell_size=1.0, rows=4, cols=8)
        img = render(
            builtin_scene("furnace"),
            RenderSettings(width=8, height=8, spp=spp, max_depth=40, rr_depth=100, wavefront=1024, core=core),
            guide=guide,
        ).image
        assert abs(float(img.mean()) - 2.0) < 0.03
        seen = guide.visits > 50
        errors.append(float((guide.Q[seen] - 1.0).abs().mean()))
        means.append(float((guide.Q * guide.visits).sum() / guide.visits.sum()))
    assert errors[1] < errors[0] and errors[1] < bound, errors
    assert means[0] < means[1] and low < means[1] < 1.05, means


@pytest.mark.slow
@pytest.mark.parametrize("strategy", ["mis", "bsdf"])
def test_guided_and_unguided_agree_and_are_deterministic(strategy):
    scene = builtin_scene("cornell-box")
    settings = RenderSettings(width=2, height=2, spp=16384, seed=3, strategy=strategy)
    plain = render(scene, settings).image
    guided = render(scene, settings, guide=QGuide(0.25)).image
    # BSDF sampling alone sees the small light rarely: two independent unguided renders
    # of this 2x2 image differ by relMSE 1e-3..6e-3 (measured over 4 seeds)
    assert rel_mse(guided, plain) < (1e-3 if strategy == "mis" else 1e-2)
    again = render(scene, settings, guide=QGuide(0.25)).image
    assert torch.equal(guided, again)


@pytest.mark.slow
def test_frozen_guide_renders_the_same_image():
    scene = builtin_scene("cornell-box")
    guide = _trained_guide(spp=64)
    guide.learning = False
    before = guide.Q.clone()
    settings = RenderSettings(width=2, height=2, spp=8192, seed=5)
    frozen = render(scene, settings, guide=guide).image
    assert torch.equal(guide.Q, before)
    assert rel_mse(frozen, render(scene, settings).image) < 2e-3


@pytest.mark.slow
def test_guiding_benchmark_and_cli(tmp_path, monkeypatch, capsys):
    import json

    from rendering.cli import main

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    rc = main(
        [
            "bench",
            "guiding",
            "--scenes",
            "cornell-box",
            "--size",
            "8",
            "--spp",
            "4,8",
            "--reference-spp",
            "64",
            "--out",
            str(tmp_path),
            "--no-progress",
        ]
    )
    assert rc == 0
    result = json.loads((tmp_path / "guiding.json").read_text())
    assert result["methods"] == ["mis", "q-learning", "sd-tree", "neural"]
    for method in ("q-learning", "sd-tree", "neural"):
        summary = result["summary"]["cornell-box"][method]
        assert set(summary["equal_spp_rmse_ratio"]) == {"4", "8"}
        assert all(math.isfinite(v) and v > 0 for v in summary["equal_time_rmse_ratio"].values())
        assert all(v > 0 for v in summary["guide_bytes"].values())
    assert (tmp_path / "guiding.png").is_file() and (tmp_path / "guiding_images.png").is_file()
    rc = main(
        [
            "render",
            "--scene",
            "cornell-box",
            "--spp",
            "4",
            "--width",
            "8",
            "--height",
            "8",
            "--guiding",
            "q-learning",
            "--guide-training-spp",
            "4",
            "--no-progress",
            "--out",
            str(tmp_path / "g.exr"),
        ]
    )
    stats = json.loads((tmp_path / "g.json").read_text())
    assert rc == 0 and stats["guiding"]["cells"] > 0 and stats["guiding"]["training"]["spp"] == 4
    # the SD-tree from the command line, within a time budget: its iterations are in the JSON
    out = tmp_path / "sd.exr"
    size = ["--width", "8", "--height", "8"]
    budget = ["--time-budget", "0.5", "--guide-rho", "0.05", "--no-progress", "--out", str(out)]
    rc = main(["render", "--scene", "door", *size, "--guiding", "sd-tree", *budget])
    stats = json.loads(out.with_suffix(".json").read_text())
    assert rc == 0 and stats["guiding"]["method"] == "sd-tree" and stats["guiding"]["rho"] == 0.05
    assert len(stats["iterations"]) >= 2 and stats["spp"] == sum(it["passes"] for it in stats["iterations"])
    assert main(["render", "--guide-training-spp", "4", "--out", str(tmp_path / "x.exr")]) == 2
    assert "needs --guiding" in capsys.readouterr().err


def test_reference_noise_correction_is_unbiased():
    """E[(I - R)^2 - (A - B)^2 / 4] = E[(I - T)^2] for a reference R = (A + B) / 2 of two
    independent halves of the true image T (the equal-time guiding benchmark's errors)."""
    from rendering.bench.guiding_time import corrected_errors

    g = np.random.default_rng(0)
    truth = g.uniform(0.1, 1.0, (512, 512, 3))  # 786k values: the estimate is within 2 % (1 sigma)
    image = truth + g.normal(0, 0.05, truth.shape)
    a, b = (truth + g.normal(0, 0.2, truth.shape) for _ in range(2))  # references noisier than the image
    errors = corrected_errors(image, a, b)
    true_mse = float(np.mean((image - truth) ** 2))
    assert abs(errors["mse"] / true_mse - 1) < 0.1  # 0.0025 from a raw MSE about 9x larger
    assert errors["raw_mse"] > 5 * true_mse


def test_a_hemisphere_of_too_many_patches_is_refused():
    with pytest.raises(
        ValueError, match=r"rows=100000, cols=16: patches per hemisphere side must be in \[1, 64\]"
    ):
        QGuide(cell_size=1.0, rows=100000)


@pytest.mark.slow
def test_the_kernels_cell_lookup_is_the_guides():
    """The compiled core's O(1) slot grid gives every key the slot QGuide.cells gives it
    (-1 for keys the guide does not hold, inside and outside the grid's box), and the
    binary-search fallback (a box too large to tabulate) agrees."""
    from rendering.guiding import qlearning_numba as qk

    guide = _trained_guide(spp=4)
    grid, box = guide.slot_grid, guide.slot_grid_box
    assert grid.size == int(np.prod(box[3:])) * 6 and (grid >= 0).sum() == guide.stats()["cells"]
    rng = np.random.default_rng(0)
    p = torch.from_numpy(rng.uniform(-1.5, 1.5, (4000, 3)))
    n = torch.from_numpy(rng.normal(size=(4000, 3)))
    keys = torch.cat([guide._keys(p, n), guide.keys])  # random points, then every held cell
    guide.learning = False  # QGuide's own lookup, allocating nothing
    want = guide._slots_of_keys(keys)
    empty = np.zeros(0, np.int32)
    for k, w in zip(keys.tolist(), want.tolist()):
        assert qk.grid_slot(grid, box, guide.keys.numpy(), guide.slots.numpy(), k) == w
        assert qk.grid_slot(empty, box, guide.keys.numpy(), guide.slots.numpy(), k) == w
    assert (want[:4000] == -1).any() and (want[:4000] >= 0).any()


@pytest.mark.slow
@pytest.mark.parametrize("core", ["torch", "numba"])
def test_mis_weights_of_a_guided_render_sum_to_one(core):
    """Both MIS weights take the mixture's cosine part (1 - beta) cos / pi for the BSDF
    side (``pathtracer.trace``): under a guide drawing 90 % of the directions, in the room
    lit through a window (NEE and BSDF sampling both reach the large emitter outside), the
    guided image is the unguided one. Weights that do not sum to one fail here: the
    emitter hit's weight from the full mixture while NEE's takes the cosine part gave
    relMSE 3.3e-3 against a 65536-spp render on the torch core, against 2.3e-4 (and
    unguided 3.0e-4) when they match. (Against an unguided render of as many samples the
    matched weights' relMSE was 2.7e-4 to 1.8e-3 over seeds 7-11: so 32768 guided
    samples against 262144 unguided ones, 1.9e-4 to 9.4e-4 at 16384 against 65536.)"""
    scene = builtin_scene("window")
    settings = RenderSettings(width=2, height=2, spp=32768, seed=7, core=core)
    guide = QGuide(cell_size=0.25, beta=0.9)
    render(scene, RenderSettings(width=8, height=8, spp=16, core=core), guide=guide)
    guide.learning = False
    guided = render(scene, settings, guide=guide).image
    reference = render(scene, RenderSettings(width=2, height=2, spp=262144, seed=99)).image
    assert rel_mse(guided, reference) < 1.5e-3


@pytest.mark.slow
def test_equal_time_benchmark_runs_each_seeds_methods_back_to_back_and_takes_medians(tmp_path, monkeypatch):
    """``bench guiding`` at equal time over two seeds: each (budget, seed) runs unguided and
    every guide back to back (a drift of the machine's speed meets them alike), and the
    summary's relMSE ratio is the ratio of the medians over the seeds, the single seeds'
    ratios beside it."""
    import json

    from rendering.cli import main

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    argv = ["bench", "guiding", "--scenes", "cornell-box", "--size", "8", "--budgets", "0.2"]
    argv += ["--methods", "q-learning", "--seeds", "1,2", "--bsdf-scenes", "", "--reference-spp", "16"]
    assert main([*argv, "--out", str(tmp_path), "--no-progress"]) == 0
    result = json.loads((tmp_path / "guiding.json").read_text())
    rows = result["rows"]
    assert [(r["seed"], r["method"]) for r in rows] == [
        (1, "none"),
        (1, "q-learning"),
        (2, "none"),
        (2, "q-learning"),
    ]
    entry = result["summary"]["cornell-box"]["mis"]["q-learning"]
    ratios = [rows[1]["rel_mse"] / rows[0]["rel_mse"], rows[3]["rel_mse"] / rows[2]["rel_mse"]]
    assert entry["rel_mse_ratio_seeds"]["0.2"] == pytest.approx(ratios)
    medians = [
        float(np.median([r["rel_mse"] for r in rows if r["method"] == m])) for m in ("q-learning", "none")
    ]
    assert entry["rel_mse_ratio"]["0.2"] == pytest.approx(medians[0] / medians[1])
    assert len(entry["guided_final"]["0.2"]) == 2 and result["seeds"] == [1, 2]
    assert (tmp_path / "guiding.md").read_text().count("| cornell-box | mis | q-learning |") == 1
