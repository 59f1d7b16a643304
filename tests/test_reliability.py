"""Round 4 of the hostile and first-contact checks: nothing a user made is overwritten,
an interrupted render keeps its passes, wrong values are named (each test fails without
its fix; the item numbers are issue 51's)."""

import copy
import importlib.util
import json
import signal
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from mcnn.cli import main as mcnn_main
from mcnn.files import OutputDirError, check_output_files, locked_output_dir, locked_output_file
from rendering.cli import main as render_main
from rendering.scene.builtin import BUILTIN, CORNELL_BOX, builtin_scene
from rendering.scene.description import SceneError, load_scene, scene_from_dict

ROOT = Path(__file__).resolve().parents[1]


def idx_bytes(array: np.ndarray) -> bytes:
    """An IDX file of unsigned bytes (LeCun's format: magic 0x0000 08 ndim, big-endian sizes)."""
    header = bytes([0, 0, 0x08, array.ndim]) + b"".join(int(n).to_bytes(4, "big") for n in array.shape)
    return header + array.astype(np.uint8).tobytes()


def _tiny_exrs(folder: Path, size: int = 16) -> dict:
    from rendering.image import write_exr

    rng = np.random.default_rng(0)
    files = {}
    for name, image in {
        "in": rng.random((size, size, 3)).astype(np.float32),
        "albedo": np.full((size, size, 3), 0.5, np.float32),
        "normal": np.tile(np.array([0, 0, 1], np.float32), (size, size, 1)),
        "emission": np.zeros((size, size, 3), np.float32),
        "variance": np.full((size, size, 3), 0.01, np.float32),
    }.items():
        files[name] = folder / f"{name}.exr"
        write_exr(files[name], image)
    return files


def _denoise_args(files: dict, out) -> list[str]:
    flags = [a for k, path in files.items() for a in (f"--{k}", str(path))]
    return ["denoise", *flags, "--out", str(out)]


# -- 1. denoise --out: an existing file is refused unless --overwrite; an input always ---------
def test_denoise_refuses_an_existing_out_and_never_writes_over_an_input(tmp_path, capsys):
    files = _tiny_exrs(tmp_path)
    noisy = files["in"].read_bytes()
    assert render_main(_denoise_args(files, files["in"])) == 2
    assert "is the input --in" in capsys.readouterr().err
    assert render_main([*_denoise_args(files, files["in"]), "--overwrite"]) == 2  # never an input
    assert files["in"].read_bytes() == noisy
    out = tmp_path / "clean.exr"
    out.write_bytes(b"mine")
    assert render_main(_denoise_args(files, out)) == 2
    assert "pass --overwrite" in capsys.readouterr().err and out.read_bytes() == b"mine"
    (tmp_path / "fresh.png").write_bytes(b"mine too")  # the companion preview counts as well
    assert render_main(_denoise_args(files, tmp_path / "fresh.exr")) == 2
    assert (tmp_path / "fresh.png").read_bytes() == b"mine too"
    assert render_main([*_denoise_args(files, out), "--overwrite"]) == 0
    assert out.read_bytes() != b"mine"


# -- 2. render: every file it will write is checked before any work -----------------------
@pytest.mark.parametrize(
    "companion", [".png", ".json", ".albedo.exr", ".normal.exr", ".emission.exr", ".variance.exr",
                  ".reflected-variance.exr"],
)  # fmt: skip
def test_render_refuses_any_existing_companion_before_rendering(tmp_path, capsys, companion, monkeypatch):
    import rendering.driver

    def no_render(*args, **kwargs):
        raise AssertionError("rendered before the outputs were checked")

    monkeypatch.setattr(rendering.driver, "render", no_render)
    out = tmp_path / "shot.exr"
    mine = out.with_suffix(companion)
    mine.write_bytes(b"a user's file")
    args = ["render", "--spp", "1", "--width", "8", "--height", "8", "--aovs", "--out", str(out)]
    assert render_main(args) == 2
    assert str(mine) in capsys.readouterr().err
    assert mine.read_bytes() == b"a user's file" and not out.exists()


def test_check_output_files_names_every_existing_file(tmp_path):
    a, b = tmp_path / "a.exr", tmp_path / "a.png"
    a.write_bytes(b"1")
    b.write_bytes(b"2")
    with pytest.raises(OutputDirError, match="a.exr, .*a.png"):
        check_output_files([a, b])
    assert check_output_files([a, b], overwrite=True) == [a, b]
    with pytest.raises(OutputDirError, match="is the input --in"):
        check_output_files([a], overwrite=True, inputs={"--in": str(tmp_path / "." / "a.exr")})


# -- 3. an interrupted render keeps the passes it finished ---------------------------------
class _StopAfter:
    """A stop event that is set once it has been asked ``n`` times (one question a round)."""

    def __init__(self, n: int):
        self.n, self.asked = n, 0

    def is_set(self) -> bool:
        self.asked += 1
        return self.asked > self.n


def test_a_stopped_render_returns_the_passes_it_finished(monkeypatch):
    import rendering.driver
    from rendering.driver import RenderSettings, render

    monkeypatch.setattr(rendering.driver, "COMPILED_PATHS_PER_CALL", 256)  # a pass per call and round
    scene = builtin_scene("cornell-box")
    settings = RenderSettings(width=16, height=16, spp=64, seed=1, wavefront=256)
    partial = render(scene, settings, stop=_StopAfter(5))
    assert partial.stats["partial"] and partial.stats["spp_asked"] == 64
    done = partial.stats["spp"]
    assert 1 <= done < 64 and torch.isfinite(partial.image).all()
    same = render(scene, RenderSettings(width=16, height=16, spp=done, seed=1, wavefront=256))
    assert not same.stats["partial"]
    torch.testing.assert_close(partial.image, same.image, rtol=1e-12, atol=1e-12)
    with pytest.raises(KeyboardInterrupt):  # nothing finished: nothing to keep
        render(scene, settings, stop=_StopAfter(0))


@pytest.mark.slow
@pytest.mark.parametrize("rounds", [0, 1, 2, 3, 5, 8, 13, 40])
def test_a_guided_budget_render_stops_cleanly_at_any_round(monkeypatch, rounds):
    """Stopped in the probe, in training, in the duel of frozen and unguided passes, or in the
    final iteration: the finished passes, or a KeyboardInterrupt before the first one."""
    import rendering.driver
    from rendering.driver import RenderSettings, render
    from rendering.guiding import make_guide

    monkeypatch.setattr(rendering.driver, "COMPILED_PATHS_PER_CALL", 64)
    scene = builtin_scene("cornell-box")
    settings = RenderSettings(width=8, height=8, spp=1, seed=2)
    try:
        result = render(
            scene, settings, guide=make_guide("q-learning", scene), time_budget=30.0, stop=_StopAfter(rounds)
        )
    except KeyboardInterrupt:
        assert rounds == 0
        return
    assert result.stats["partial"] and result.stats["spp"] >= 1 and torch.isfinite(result.image).all()


@pytest.mark.slow
def test_ctrl_c_during_a_render_writes_the_finished_passes_marked_partial(tmp_path):
    out = tmp_path / "long.exr"
    args = ["render", "--spp", "1000000", "--width", "16", "--height", "16", "--no-progress", "--aovs"]
    proc = subprocess.Popen(
        [sys.executable, "-c", "import sys, mcnn_entry; sys.exit(mcnn_entry.mcnn_render())", *args,
         "--out", str(out)],
        stderr=subprocess.PIPE, text=True, cwd=ROOT,
    )  # fmt: skip
    lock = tmp_path / ".long.exr.lock"
    deadline = time.monotonic() + 240
    while not lock.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(3.0)  # past the guide-free warm-up: passes are being traced
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=240)
    assert proc.returncode == 130, err
    stats = json.loads(out.with_suffix(".json").read_text())
    assert stats["partial"] is True and 1 <= stats["spp"] < 1000000 and stats["spp_asked"] == 1000000
    assert "interrupted after" in err and "Traceback" not in err
    for suffix in (".exr", ".png", ".albedo.exr", ".reflected-variance.exr"):
        assert out.with_suffix(suffix).is_file()
    assert not lock.exists()  # item 20: no stale lock


# -- 4, 5. benchmarks and examples write under runs/ by default; one rule for an --out ----------
def _subparsers(parser):
    import argparse

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield name, sub
                yield from ((f"{name} {n}", s) for n, s in _subparsers(sub))


@pytest.mark.parametrize("cli", ["mcnn", "mcnn-render"])
def test_no_benchmark_writes_into_the_committed_benchmarks_by_default(cli):
    from mcnn.cli import build_parser as mcnn_parser
    from rendering.cli import build_parser as render_parser

    parser = mcnn_parser() if cli == "mcnn" else render_parser()
    benches = [(n, p) for n, p in _subparsers(parser) if n.startswith("bench ")]
    assert len(benches) >= 6
    for name, p in benches:
        assert p.get_default("out").startswith("runs/"), (name, p.get_default("out"))
        assert p.get_default("out_product").endswith(".json") and p.get_default("overwrite") is False, name


def test_bench_paths_refuses_an_out_that_holds_a_run_before_any_work(tmp_path, capsys, monkeypatch):
    import mcnn.cli

    def no_data(args):
        raise AssertionError("loaded the data before refusing the --out")

    monkeypatch.setattr(mcnn.cli, "_load", no_data)
    (tmp_path / "accuracy_vs_paths.json").write_text("{}")
    args = ["bench", "paths", "--dataset", "digits", "--out", str(tmp_path)]
    assert mcnn_main(args) == 2
    assert "already holds accuracy_vs_paths.json" in capsys.readouterr().err
    with pytest.raises(AssertionError, match="loaded the data"):  # --overwrite: on to the work
        mcnn_main([*args, "--overwrite"])
    (tmp_path / "accuracy_vs_paths.json").unlink()
    (tmp_path / "accuracy_vs_paths.json").mkdir()  # item 23: found before hours of training
    assert mcnn_main([*args, "--resume"]) == 2
    assert "cannot be replaced" in capsys.readouterr().err


def _load_example(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "examples" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_gpt_small_writes_under_runs_and_refuses_an_earlier_run(tmp_path, monkeypatch, capsys):
    gpt = _load_example("gpt")
    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs" / "gpt-small").mkdir(parents=True)
    (tmp_path / "runs" / "gpt-small" / "gpt.json").write_text("{}")
    with pytest.raises(SystemExit) as exit_:
        gpt.main(["--small"])  # refused before any training
    assert exit_.value.code == 2 and "runs/gpt-small already holds gpt.json" in capsys.readouterr().err


# -- 6, 7. overlapping emitters and surfaces, with a tolerance of the shapes' own size -----------
def _with(extra: dict) -> dict:
    d = copy.deepcopy(CORNELL_BOX)
    d["shapes"].append(extra)
    return d


def _light() -> dict:
    return copy.deepcopy(next(s for s in CORNELL_BOX["shapes"] if s["material"] == "light"))


@pytest.mark.parametrize("offset", [(0, 1e-7, 0), (0, 0, 1e-7), (0.23, 0, 0), (0.1, 0, 0.1)])
def test_overlapping_copies_of_a_light_are_refused(offset):
    light = _light()
    m = np.array(light["to_world"], dtype=float)
    m[:3, 3] += offset  # a near-duplicate, or one covering half (a quarter) of the other
    light["to_world"] = m.tolist()
    with pytest.raises(SceneError, match="counts its light twice"):
        scene_from_dict(_with(light))


def test_surfaces_of_two_materials_on_one_plane_are_refused_boxes_of_one_are_not():
    patch = {
        "type": "rectangle",
        "material": "red",
        "to_world": [[0.3, 0, 0, 0], [0, 0, 0.3, -1], [0, -0.3, 0, 0]],
    }
    with pytest.raises(SceneError, match="two materials"):
        scene_from_dict(_with(patch))  # a red patch on the white floor, facing up as it does
    for name in BUILTIN:  # joined boxes, boxes on floors, walls sharing edges: all still load
        builtin_scene(name)


@pytest.mark.parametrize("far", [1e6, 1e12])
def test_a_far_away_shape_does_not_merge_the_others(far):
    """The Cornell box's floor and ceiling are 2 apart; a rectangle at x = 1e12 made the old,
    scene-relative tolerance call them coincident."""
    extra = {
        "type": "rectangle",
        "material": "white",
        "to_world": [[1, 0, 0, far], [0, 1, 0, 0], [0, 0, 1, 0]],
    }
    scene = scene_from_dict(_with(extra))
    assert len(scene.quads) == len(builtin_scene("cornell-box").quads) + 1


def test_a_light_on_the_far_side_of_a_wall_is_no_overlap():
    light = _light()  # the same light, turned to face up, back to back with the original
    m = np.array(light["to_world"], dtype=float)
    m[:3, 2] *= -1
    light["to_world"] = m.tolist()
    scene_from_dict(_with(light))


# -- 8. bench paths --resume: damaged values are named -----------------------------------------
def _partial_results(tmp_path, runs):
    from mcnn.train import TrainConfig

    config = TrainConfig(epochs=1)
    (tmp_path / "accuracy_vs_paths.json").write_text(
        json.dumps({"dataset": "toy", "sizes": [4, 2], "train_config": config.__dict__, "runs": runs})
    )
    return config


def _run(**kw) -> dict:
    run = {"walk": "sobol", "paths_per_input": 2, "seed": 0, "test_accuracy": 0.5, "nnz": 8, "density": 0.5}
    run.update(seconds_per_epoch=0.1, latency_ms_batch1=0.01, latency_ms_batch256=0.1)
    return {**run, **kw}


@pytest.mark.parametrize(
    "runs, match",
    [
        ([_run(test_accuracy=float("nan"))], "test_accuracy=nan"),
        ([_run(test_accuracy=17.0)], "test_accuracy=17.0"),
        ([_run(density=0.0)], "density=0.0"),
        ([_run(seconds_per_epoch=-1.0)], "seconds_per_epoch=-1.0"),
        ([_run(), _run()], "run 1 .*same configuration as run 0"),
        ([_run(walk="sobool")], "unknown walk 'sobool'"),
    ],
)
def test_damaged_partial_results_are_refused_naming_the_run(tmp_path, runs, match):
    from mcnn.bench.paths import _finished_runs

    config = _partial_results(tmp_path, runs)
    with pytest.raises(ValueError, match=match):
        _finished_runs(tmp_path, "toy", (4, 2), config)


def test_good_partial_results_are_taken(tmp_path):
    from mcnn.bench.paths import _finished_runs

    runs = [_run(), _run(seed=1), _run(walk="sobol-block8"), _run(walk="dense", paths_per_input=None)]
    config = _partial_results(tmp_path, runs)
    assert len(_finished_runs(tmp_path, "toy", (4, 2), config)) == 4


# -- 9. train --resume may grow --epochs, not shrink them -----------------------------------------
def test_resume_with_fewer_epochs_is_refused(tmp_path, capsys):
    args = [
        "train",
        "--dataset",
        "digits",
        "--sizes",
        "64,16,10",
        "--out",
        str(tmp_path / "run"),
        "--no-progress",
    ]
    assert mcnn_main([*args, "--epochs", "2"]) == 0
    metrics = (tmp_path / "run" / "metrics.json").read_bytes()
    assert mcnn_main([*args, "--epochs", "1", "--resume"]) == 2
    assert "has 2 of 2 epochs; --epochs may grow, not shrink" in capsys.readouterr().err
    assert (tmp_path / "run" / "metrics.json").read_bytes() == metrics  # nothing rewritten


# -- 10. scene values of the wrong type are SceneErrors naming the key --------------------------
@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda d: d["materials"]["white"].update(reflectance="010"), "white.* reflectance"),
        (lambda d: d["materials"]["white"].update(reflectance=[True, 0, 0]), "white.* reflectance"),
        (lambda d: d["materials"]["light"].update(emission=None), "light.* emission"),
        (lambda d: d.update(camera={"vfov_degrees": True}), "vfov_degrees"),
        (lambda d: d.update(camera={"vfov_degrees": "40"}), "vfov_degrees"),
        (lambda d: d.update(camera={"vfov_degrees": None}), "vfov_degrees"),
        (lambda d: d["shapes"][0].update(material=["white"]), "shape 0.* material"),
        (lambda d: d["shapes"][0].update(material={"a": 1}), "shape 0.* material"),
        (lambda d: d["shapes"][0].update(type=["rectangle"]), "shape 0"),
        (lambda d: d["shapes"][0].update(to_world="identity"), "shape 0"),
        (lambda d: d["shapes"][0].update(to_world=[[True, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]), "shape 0"),
        (lambda d: d.update(name=7), "scene name"),
    ],
)
def test_scene_values_of_the_wrong_type_are_named(edit, match):
    d = copy.deepcopy(CORNELL_BOX)
    d = json.loads(json.dumps(d))
    edit(d)
    with pytest.raises(SceneError, match=match):
        scene_from_dict(d)


# -- 11. a firefly stays local ---------------------------------------------------------------
@pytest.fixture(scope="module")
def render_64():
    from rendering.driver import RenderSettings, render

    return render(builtin_scene("cornell-box"), RenderSettings(width=64, height=64, spp=16, seed=0))


@pytest.mark.parametrize("value", [1e4, 1e6, 3e38])
def test_a_firefly_stays_local(render_64, value):
    from rendering.denoise import OnnxDenoiser

    denoiser = OnnxDenoiser()
    image = render_64.image.float().numpy()
    kw = {
        "albedo": render_64.albedo.float().numpy(),
        "normal": render_64.normal.float().numpy(),
        "emission": render_64.emission.float().numpy(),
        "variance": render_64.reflected_variance.float().numpy(),
    }
    base = denoiser(image, **kw)
    hot = image.copy()
    hot[30, 20] = value
    out = denoiser(hot, **kw)
    change = np.abs(out - base).max(axis=2)
    yy, xx = np.mgrid[:64, :64]
    far = np.maximum(abs(yy - 30), abs(xx - 20)) > 4
    assert change[far].max() < 0.02 * float(base.mean())  # was 8.2 at 1e6 (0.0016 now, mean 0.146)
    assert (change > 1e-2).sum() <= 25  # was 631 at 1e6
    assert out[30, 20].min() > 0.9 * min(value, 1e6)  # the firefly itself is kept (inputs clamp at 1e6)


def test_no_pixel_of_an_ordinary_render_is_split_as_a_firefly(render_64):
    from rendering.denoise.model import split_fireflies

    color = np.maximum(render_64.image.float().numpy() - render_64.emission.float().numpy(), 0)
    variance = render_64.reflected_variance.float().numpy()[..., :1]
    _, cut = split_fireflies(color, render_64.albedo.float().numpy(), variance)
    assert not cut.any()


# -- 12. a sparsified or compressed transformer layer runs in eval -----------------------------
def _encoders():
    torch.manual_seed(0)
    layer = nn.TransformerEncoderLayer(32, 4, 64, dropout=0.0, batch_first=True)
    encoder = nn.TransformerEncoder(nn.TransformerEncoderLayer(32, 4, 64, dropout=0.0, batch_first=True), 2)
    return [layer, encoder]


@pytest.mark.parametrize("convert", ["sparsify", "compress"])
@pytest.mark.parametrize("which", [0, 1])
def test_converted_transformer_layers_run_in_eval_and_inference(convert, which):
    import mcnn

    model = _encoders()[which]
    converted = (
        mcnn.sparsify(model, paths_per_input=4)
        if convert == "sparsify"
        else mcnn.compress(model, fraction=0.3)
    )
    x = torch.randn(3, 5, 32)
    mask = torch.zeros(3, 5, dtype=torch.bool)
    mask[0, 3:] = True
    kw = {"src_key_padding_mask": mask}
    trained_mode = converted.train()(x, **kw)  # dropout 0: train mode computes the same function
    converted.eval()
    with torch.inference_mode():
        inference = converted(x, **kw)
    with torch.no_grad():
        evaluated = converted(x, **kw)
    assert inference.shape == evaluated.shape == model.eval()(x, **kw).shape == (3, 5, 32)
    torch.testing.assert_close(inference[~mask], trained_mode.detach()[~mask], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(evaluated, inference)


def test_a_sparsified_transformer_classifier_trains_and_evaluates():
    """A toy task (does token 1 occur in the sequence?) learnt by a sparsified encoder layer,
    scored in eval + no_grad, where torch's fused path failed before."""
    import mcnn

    torch.manual_seed(0)
    emb, layer, head = (
        nn.Embedding(8, 32),
        nn.TransformerEncoderLayer(32, 4, 64, 0.0, batch_first=True),
        nn.Linear(32, 2),
    )
    model = mcnn.sparsify(nn.Sequential(emb, layer), paths_per_input=8)
    head = head
    x = torch.randint(2, 8, (512, 6))
    y = torch.randint(0, 2, (512,))
    x[y == 1, torch.randint(0, 6, (int(y.sum()),))] = 1
    opt = torch.optim.Adam([*model.parameters(), *head.parameters()], lr=3e-3)
    for _ in range(150):
        loss = nn.functional.cross_entropy(head(model(x).mean(dim=1)), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        accuracy = float((head(model(x).mean(dim=1)).argmax(1) == y).float().mean())
    assert accuracy > 0.9


# -- 13. block-int8 with s8 activations on a CPU without VNNI warns at export ------------------
def test_s8_block_int8_export_warns_on_a_cpu_without_vnni(tmp_path, monkeypatch):
    import mcnn.export
    from mcnn.mlp import PathMLP

    model = PathMLP((64, 32, 10), block=8, num_paths=16, seed=0).eval()
    calibration = torch.rand(32, 64)
    monkeypatch.setattr(mcnn.export, "int8_saturates", lambda: True)
    with pytest.warns(UserWarning, match="without VNNI.*wrong logits"):
        mcnn.export.export_onnx(model, tmp_path / "m.onnx", "block-int8", calibration=calibration,
                                block_int8_activations="s8")  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # u8 on such a CPU: no warning
        mcnn.export.export_onnx(model, tmp_path / "u.onnx", "block-int8", calibration=calibration,
                                block_int8_activations="u8")  # fmt: skip


# -- 14. a negative or zero multiplicity in a state dict is refused -------------------------------
@pytest.mark.parametrize("block", [None, 8])
def test_non_positive_multiplicity_is_refused(block):
    from mcnn.mlp import PathMLP

    walk = {"block": block, "num_paths": 16} if block else {"paths_per_input": 2}
    model = PathMLP((64, 32, 10), seed=0, **walk)
    layer = model.layers[0]
    state = {k: v.clone() for k, v in layer.state_dict().items()}
    state["multiplicity"][1] = -2
    with pytest.raises(RuntimeError, match="multiplicity: -2 at edge 1, expected >= 1"):
        layer.load_state_dict(state)


# -- 15. the scene format: documented, example files, any built-in scene as JSON ----------------
def test_every_example_scene_file_loads_and_renders():
    from rendering.driver import RenderSettings, render

    files = sorted((ROOT / "examples" / "scenes").glob("*.json"))
    assert {f.stem for f in files} >= {"cornell-box", "door-ajar", "spheres"}
    for f in files:
        image = render(load_scene(f), RenderSettings(width=16, height=16, spp=4)).image
        assert torch.isfinite(image).all() and (float(image.mean()) > 0 or f.stem == "door-ajar")


@pytest.mark.parametrize("name", list(BUILTIN))
def test_dump_scene_writes_every_builtin_scene_as_a_file_that_loads_the_same(tmp_path, capsys, name):
    from rendering.scene.packed import pack

    out = tmp_path / f"{name}.json"
    assert render_main(["dump-scene", name, "--out", str(out)]) == 0
    again, original = pack(load_scene(out)).tensors, pack(builtin_scene(name)).tensors
    for key, value in original.items():
        if torch.is_tensor(value):
            torch.testing.assert_close(again[key], value, rtol=0, atol=0)
    assert render_main(["dump-scene", name, "--out", str(out)]) == 2  # it exists
    capsys.readouterr()
    assert render_main(["dump-scene", name]) == 0
    assert json.loads(capsys.readouterr().out) == json.loads(out.read_text())


def test_the_scene_format_doc_names_every_key():
    from rendering.scene import description

    doc = (ROOT / "docs" / "scene-format.md").read_text()
    keys = description.SCENE_KEYS | description.MATERIAL_KEYS | description.CAMERA_KEYS
    keys |= {k for ks in description.SHAPE_KEYS.values() for k in ks} | set(description.SHAPE_KEYS)
    missing = sorted(k for k in keys if f"`{k}`" not in doc and f'`"{k}"`' not in doc)
    assert not missing, f"docs/scene-format.md does not name {missing}"


# -- 17. --data-dir: a missing one is refused; the files read are recorded -----------------------
def test_a_missing_data_dir_is_refused(tmp_path):
    from mcnn.data import DatasetError, load_dataset

    with pytest.raises(DatasetError, match="--data-dir .*nowhere: no such directory"):
        load_dataset("fashion-mnist", tmp_path / "nowhere")


def test_metrics_record_the_data_files_and_their_sha256(tmp_path):
    from mcnn.data import IDXDatasetSpec, load_idx_dataset, sha256_of

    rng = np.random.default_rng(0)
    names = {"train": ("tr-img", "tr-lab"), "test": ("te-img", "te-lab")}
    for split, n in (("train", 20), ("test", 10)):
        (tmp_path / names[split][0]).write_bytes(idx_bytes(rng.integers(0, 255, (n, 4, 4)).astype(np.uint8)))
        (tmp_path / names[split][1]).write_bytes(idx_bytes(rng.integers(0, 3, n).astype(np.uint8)))
    spec = IDXDatasetSpec("toy", names, 3, {})
    train_set, _ = load_idx_dataset(spec, tmp_path, download_missing=False)
    assert train_set.files == {
        str((tmp_path / f).resolve()): sha256_of(tmp_path / f) for p in names.values() for f in p
    }
    from mcnn.mlp import PathMLP
    from mcnn.train import TrainConfig, train

    config = TrainConfig(epochs=1, progress=False)
    metrics = train(
        PathMLP((16, 8, 3), paths_per_input=2), train_set, train_set, config, out_dir=tmp_path / "run"
    )
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["data_files"] == train_set.files
    assert metrics["data_files"] == train_set.files


# -- 19. Ctrl-C while the console scripts import torch: one line, status 130 ---------------------
@pytest.mark.slow
@pytest.mark.parametrize("entry", ["mcnn", "mcnn_render"])
def test_ctrl_c_during_start_up_prints_one_line(entry):
    proc = subprocess.Popen(
        [sys.executable, "-c", f"import sys, mcnn_entry; sys.exit(mcnn_entry.{entry}())", "--help"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=ROOT,
    )  # fmt: skip
    time.sleep(0.5)  # after mcnn_entry installed its handler, inside the imports (torch takes seconds)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "Traceback" not in err, err


# -- 20. a refused command leaves no folder; a finished one no lock --------------------------------
def test_a_refused_train_leaves_no_empty_out_folder(tmp_path, capsys):
    out = tmp_path / "new" / "run"
    assert mcnn_main(["train", "--dataset", "digits", "--sizes", "10,10", "--out", str(out)]) == 2
    assert "--sizes starts with 10" in capsys.readouterr().err
    assert not out.exists() and not out.parent.exists()


def test_locks_are_removed_when_the_run_ends(tmp_path):
    with locked_output_dir(tmp_path / "d") as d:
        assert (d / ".mcnn.lock").exists()
        (d / "result").write_text("1")
    assert not (tmp_path / "d" / ".mcnn.lock").exists() and (tmp_path / "d" / "result").exists()
    with locked_output_file(tmp_path / "a.exr"):
        assert (tmp_path / ".a.exr.lock").exists()
    assert not (tmp_path / ".a.exr.lock").exists()
    with locked_output_dir(tmp_path / "empty"):
        pass
    assert not (tmp_path / "empty").exists()  # made for the run, left empty: removed


def test_a_lock_is_still_exclusive(tmp_path):
    with locked_output_dir(tmp_path):
        with pytest.raises(OutputDirError, match="in use by another mcnn run"):
            with locked_output_dir(tmp_path):
                pass
    holders = []

    def hold():
        try:
            with locked_output_file(tmp_path / "x.exr", overwrite=True):
                holders.append(1)
                time.sleep(0.05)
        except OutputDirError:
            pass

    threads = [threading.Thread(target=hold) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert holders  # someone held it; never two at once is the flock's (each thread its own open file)


# -- 21. the README's set-up line works as root and as a user -------------------------------------
def test_the_readme_set_up_line_needs_no_sudo_binary():
    readme = (ROOT / "README.md").read_text()
    block = readme.split("## Set-up")[1].split("```bash")[1].split("```")[0]
    for line in block.strip().splitlines():
        assert not line.strip().startswith("sudo "), line
        assert " sudo " not in f" {line} " or "command -v sudo" in line or "id -u" in line, line


# -- 22. denoise names the AOVs the shipped model was trained on -----------------------------------
def test_denoise_hint_names_the_emission_and_the_reflected_variance(tmp_path, capsys):
    files = _tiny_exrs(tmp_path)
    del files["emission"], files["variance"]
    args = _denoise_args(files, tmp_path / "o.exr")
    assert render_main(args) == 2
    err = capsys.readouterr().err
    assert "--emission OUT.emission.exr" in err and "--variance OUT.reflected-variance.exr" in err


# -- 23. bad values are found before any work --------------------------------------------------
@pytest.mark.parametrize("levels", ["1,4,32", "99999999999999999999"])
def test_input_levels_outside_input_spp_are_refused_before_any_view_is_rendered(
    tmp_path, capsys, monkeypatch, levels
):
    import rendering.denoise.data

    def no_views(*args, **kwargs):
        raise AssertionError("rendered views before checking --input-levels")

    monkeypatch.setattr(rendering.denoise.data, "load_views", no_views)
    args = ["train-denoiser", "--input-spp", "1,4,16", "--input-levels", levels, "--out", str(tmp_path / "d")]
    assert render_main(args) == 2
    assert "are not among --input-spp 1,4,16" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


@pytest.mark.parametrize("value", ["0", "-3"])
def test_expected_batch_bounds_are_named_alike(value, capsys):
    with pytest.raises(SystemExit):
        mcnn_main(["export", "--checkpoint", "x.pt", "--out", "x.onnx", "--expected-batch", value])
    assert "expected an integer >= 1" in capsys.readouterr().err


# -- 18. one measured first-compile figure per CPU kind, said before every compile ----------------
def test_the_compile_notice_quotes_the_measured_figure_and_only_when_it_compiles(monkeypatch):
    from rendering.guiding.options import GUIDE_SD_TREE
    from rendering.tracer import pathtracer_numba

    monkeypatch.setattr(pathtracer_numba, "will_compile", lambda kind=0: True)
    notice = pathtracer_numba.compile_notice(GUIDE_SD_TREE, "the loop")
    figures = [
        f"about {s:.0f} s"
        for _, table in pathtracer_numba.FIRST_COMPILE_SECONDS.values()
        for s in table.values()
    ]
    assert notice.startswith("compiling the loop") and any(f in notice for f in figures)
    monkeypatch.setattr(pathtracer_numba, "will_compile", lambda kind=0: False)
    assert pathtracer_numba.compile_notice(GUIDE_SD_TREE) is None


def test_the_readme_quotes_the_measured_compile_figures():
    from rendering.tracer.pathtracer_numba import FIRST_COMPILE_SECONDS

    readme = (ROOT / "README.md").read_text()
    for _, table in FIRST_COMPILE_SECONDS.values():
        for seconds in table.values():
            assert f"{seconds:.0f} s" in readme, seconds


BENCHES = [
    ("mcnn", name, product)
    for name, product in [("paths", "accuracy_vs_paths.json"), ("sampling", "sampling.json"),
                          ("inference", "inference.json"), ("processes", "processes.json"),
                          ("scaling", "scaling.json"), ("kernels", "kernels.json")]
] + [
    ("mcnn-render", name, product)
    for name, product in [("convergence", "render_convergence.json"), ("guiding", "guiding.json"),
                          ("guide-options", "guide_options.json"), ("processes", "render_processes.json"),
                          ("denoise-scenes", "denoise_scenes.json"), ("denoise", "denoise.json")]
]  # fmt: skip


@pytest.mark.parametrize("cli, bench, product", BENCHES)
def test_every_benchmark_refuses_an_out_that_holds_its_results(tmp_path, capsys, cli, bench, product):
    (tmp_path / product).write_text('{"mine": 1}')
    extra = ["--models", "shipped=rendering/models/denoiser.onnx"] if bench == "denoise-scenes" else []
    main = mcnn_main if cli == "mcnn" else render_main
    assert main(["bench", bench, *extra, "--out", str(tmp_path)]) == 2  # before any work
    assert f"already holds {product}" in capsys.readouterr().err
    assert json.loads((tmp_path / product).read_text()) == {"mine": 1}
