"""`mcnn-render bench denoise-scenes`: trained denoisers on the built-in scenes' cameras."""

import json

import numpy as np
import pytest

from rendering.bench.denoise_scenes import denoise_scenes_benchmark
from rendering.bench.guiding_time import reference_halves
from rendering.denoise.export import export_denoiser
from rendering.denoise.model import Denoiser
from rendering.image import psnr


@pytest.mark.slow
def test_models_and_peers_are_scored_against_the_cached_reference_halves(tmp_path, monkeypatch, capsys):
    from rendering.cli import main

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    plain = export_denoiser(Denoiser(widths=(8, 16), seed=0), tmp_path / "plain.onnx")
    noisy = export_denoiser(
        Denoiser(widths=(8, 16), seed=1, variance=True, noise_guide=True), tmp_path / "noise.onnx"
    )
    out = tmp_path / "out"
    args = ["bench", "denoise-scenes", "--models", f"plain={plain},noise={noisy}", "--scenes", "cornell-box"]
    rc = main(
        [*args, "--size", "16", "--spp", "1,4", "--reference-spp", "8", "--out", str(out), "--no-progress"]
    )
    assert rc == 0
    result = json.loads((out / "denoise_scenes.json").read_text())
    assert (out / "denoise_scenes.csv").is_file() and (out / "denoise_scenes.png").is_file()
    methods = {r["method"] for r in result["rows"]}
    assert {"noisy input", "plain", "noise", "nl-means (best strength per image)"} <= methods
    assert len(result["rows"]) == 2 * len(methods)  # every method at every spp
    # the reference is the mean of bench guiding's two cached halves, its noise estimated from them
    a, b = reference_halves("cornell-box", 16, 8)
    assert result["reference_psnr_estimate"]["cornell-box"] == pytest.approx(
        psnr(a.astype(np.float32), b.astype(np.float32)) + 10 * np.log10(4.0)
    )
    mean = result["summary"]["mean_psnr"]
    assert set(mean) == methods and all(np.isfinite(v) for m in mean.values() for v in m.values())
    assert main(["bench", "denoise-scenes", "--models", str(plain)]) != 0
    assert "is not name=model.onnx" in capsys.readouterr().err
    assert main(["bench", "denoise-scenes", "--models", "x=missing.onnx"]) != 0
    assert "missing.onnx (model 'x') does not exist" in capsys.readouterr().err
    with pytest.raises(ValueError, match="give at least one"):
        denoise_scenes_benchmark({})
