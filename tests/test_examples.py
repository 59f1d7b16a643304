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


def test_paths_vs_dense():
    out = run_example("paths_vs_dense.py")
    rows = [line.split() for line in out.splitlines()[1:]]
    assert [r[0] for r in rows] == ["sobol", "sobol", "uniform", "uniform", "dense"]
    accuracy = [float(r[-1].rstrip("%")) for r in rows]
    assert all(50 < a < 100 for a in accuracy)  # trained well above chance (10 %)


def test_compress_by_sampling():
    out = run_example("compress_by_sampling.py")
    assert out.count("of the weights") == 2 and out.count("scale-only fine-tune") == 2


def test_export_onnx(tmp_path):
    out = run_example("export_onnx.py", "--out", str(tmp_path))
    assert out.count("argmax agreement 100.0 %") + out.count("argmax agreement 99.") >= 13
    assert len(list(tmp_path.glob("*.onnx"))) == 13  # 4 formats each, + block for the block net


def test_pathlinear_in_your_cnn():
    out = run_example("pathlinear_in_your_cnn.py")
    assert "nn.Linear classifier" in out and "PathLinear classifier" in out


def test_sparsify_your_model(tmp_path):
    out = run_example("sparsify_your_model.py", "--out", str(tmp_path))
    assert "sparsified:" in out and "compressed:" in out
    errors = [float(line.rsplit("=", 1)[1]) for line in out.splitlines() if "max |ORT - torch|" in line]
    assert len(errors) == 2 and max(errors) < 1e-4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["compressed.onnx", "sparsified.onnx"]


def test_render_guide_denoise(tmp_path):
    out = run_example("render_guide_denoise.py", "--out", str(tmp_path))
    assert (tmp_path / "reference.exr").is_file()
    for name in ("noisy", "guided", "denoised"):
        assert (tmp_path / f"{name}.exr").is_file() and (tmp_path / f"{name}.png").is_file()
    assert "guide: trained on 32 spp" in out


TESTED = {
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
