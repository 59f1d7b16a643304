"""Every script in examples/ runs (at its --small size) and prints what it promises."""

import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def run_example(name: str, *args: str) -> str:
    result = subprocess.run(
        [sys.executable, str(EXAMPLES / name), "--small", *args],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert "Warning" not in result.stderr, result.stderr[-2000:]
    return result.stdout


def test_every_example_is_tested_and_documented():
    scripts = sorted(p.name for p in EXAMPLES.glob("*.py"))
    assert scripts == sorted(TESTED)
    for name in scripts:
        doc = (EXAMPLES / name).read_text().split('"""')[1]
        assert "Takes about" in doc and "--small" in doc, name


@pytest.mark.slow
def test_paths_vs_dense():
    out = run_example("paths_vs_dense.py")
    rows = [line.split() for line in out.splitlines()[1:]]
    assert [r[0] for r in rows] == ["sobol", "sobol", "uniform", "uniform", "dense"]
    accuracy = [float(r[-1].rstrip("%")) for r in rows]
    assert all(50 < a < 100 for a in accuracy)  # trained well above chance (10 %)


@pytest.mark.slow
def test_compress_by_sampling():
    out = run_example("compress_by_sampling.py")
    assert out.count("of the weights") == 2 and out.count("scale-only fine-tune") == 2
    dense = float(out.split("dense: ")[1].split(" %")[0])
    sampled = [
        float(line.split("sampled ")[1].split(" %")[0]) for line in out.splitlines() if "sampled" in line
    ]
    assert dense > 60 and len(sampled) == 2  # digits, 10 classes: chance is 10 %
    assert sampled[1] > dense - 5  # 30 % of the weights keep most of the accuracy


@pytest.mark.slow
def test_export_onnx(tmp_path):
    out = run_example("export_onnx.py", "--out", str(tmp_path))
    assert out.count("argmax agreement 100.0 %") + out.count("argmax agreement 99.") >= 14
    assert (
        len(list(tmp_path.glob("*.onnx"))) == 14
    )  # 4 formats each, + block and block-int8 for the block net


@pytest.mark.slow
def test_pathlinear_in_your_cnn():
    out = run_example("pathlinear_in_your_cnn.py")
    assert "nn.Linear classifier" in out and "PathLinear classifier" in out
    accuracy = [float(line.rsplit(" ", 2)[1]) for line in out.splitlines() if "classifier:" in line]
    assert len(accuracy) == 2 and min(accuracy) > 30  # trained: chance is 10 %


@pytest.mark.slow
def test_sparsify_your_model(tmp_path):
    out = run_example("sparsify_your_model.py", "--out", str(tmp_path))
    assert "sparsified:" in out and "compressed:" in out
    errors = [float(line.rsplit("=", 1)[1]) for line in out.splitlines() if "max |ORT - torch|" in line]
    assert len(errors) == 2 and max(errors) < 1e-4
    accuracy = [
        float(line.split("test accuracy ")[1].split(" %")[0])
        for line in out.splitlines()
        if "accuracy" in line
    ]
    assert len(accuracy) == 2 and min(accuracy) > 30 and accuracy[1] > accuracy[0] - 10
    assert sorted(p.name for p in tmp_path.iterdir()) == ["compressed.onnx", "sparsified.onnx"]


@pytest.mark.slow
def test_render_guide_denoise(tmp_path):
    out = run_example("render_guide_denoise.py", "--out", str(tmp_path))
    assert (tmp_path / "reference.exr").is_file()
    for name in ("noisy", "guided", "denoised"):
        assert (tmp_path / f"{name}.exr").is_file() and (tmp_path / f"{name}.png").is_file()
    assert "guide: trained on 32 spp" in out
    scores = {line.split(":")[0].strip(): line for line in out.splitlines() if "RMSE" in line}
    rmse = {k: float(v.split("RMSE ")[1].split(",")[0]) for k, v in scores.items()}
    shown = {
        k: float(v.split("PSNR (sRGB) ")[1].split(" dB")[0]) for k, v in scores.items() if k != "reference"
    }
    assert rmse["guided"] < 1.5 * rmse["noisy"]  # a guide of 32 passes: not much worse, unbiased
    # denoising helps, in what is seen (sRGB) and in linear radiance: the light seen directly
    # is kept out of the filter (the emission AOV), so it does not bloom (0.058 against 0.025
    # without it)
    assert shown["denoised"] > shown["noisy"] + 5
    assert rmse["denoised"] < 0.8 * rmse["noisy"]


@pytest.mark.slow
def test_gpt(tmp_path):
    import json
    import math

    out = run_example("gpt.py", "--out", str(tmp_path))
    result = json.loads((tmp_path / "gpt.json").read_text())
    rows = {r["row"]: r for r in result["rows"]}
    assert {"dense", "paths", "block-paths", "compressed"} <= set(rows)
    assert result["corpus"]["bytes"] > 500_000 and len(result["corpus"]["sha256"]) == 64
    for name, r in rows.items():
        assert r["val_loss"] < math.log(256), name  # below a uniform guess over the 256 byte values
        if name != "dense":  # sparse at the asked share (the block walk's coarsest cover may exceed it)
            assert 0.19 < r["projection_density"] < (0.5 if name == "block-paths" else 0.21), name
    assert rows["dense"]["curve"][-1]["val_loss"] < rows["dense"]["curve"][0]["val_loss"] - 0.5  # it learns
    assert rows["paths"]["peak_rss_bytes"] > rows["paths"]["rss_before_model_bytes"] > 0
    assert out.count("nats/char") == len(rows)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["gpt.csv", "gpt.json", "gpt.png"]


TESTED = {
    "gpt.py",
    "paths_vs_dense.py",
    "compress_by_sampling.py",
    "export_onnx.py",
    "pathlinear_in_your_cnn.py",
    "render_guide_denoise.py",
    "sparsify_your_model.py",
}


@pytest.fixture(autouse=True)
def _quiet_tqdm(monkeypatch):
    monkeypatch.setenv("TQDM_DISABLE", "1")
