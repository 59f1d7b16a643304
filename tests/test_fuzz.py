"""Random corruptions of every file mcnn reads end in a clear error or a correct result.

Each test takes a valid file, corrupts it (flipped bytes, truncation, inserted bytes),
and loads it: the loader must either succeed with a well-formed result or raise the
error type it documents, never another exception (a traceback), a hang or NaN. Kept to
a few dozen examples each so the suite stays short.
"""

import json
import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mcnn.data import IDX_DTYPES, DatasetError, read_idx
from mcnn.export import OnnxClassifier, export_onnx
from mcnn.mlp import PathMLP
from mcnn.train import read_checkpoint, save_checkpoint
from rendering.image import read_exr, write_exr
from rendering.scene.builtin import CORNELL_BOX
from rendering.scene.description import SceneError, scene_from_dict
from rendering.scene.packed import pack

FUZZ = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@st.composite
def corruption(draw):
    """A function bytes -> bytes: flip some bytes, truncate, or insert junk."""
    kind = draw(st.sampled_from(["flip", "truncate", "insert"]))
    position = draw(st.floats(0, 1))
    junk = draw(st.binary(min_size=1, max_size=16))

    def apply(data: bytes) -> bytes:
        i = int(position * (len(data) - 1))
        if kind == "flip":
            return data[:i] + bytes(b ^ 0xFF for b in data[i : i + len(junk)]) + data[i + len(junk) :]
        if kind == "truncate":
            return data[:i]
        return data[:i] + junk + data[i:]

    return apply


def _idx_bytes() -> bytes:
    images = np.arange(2 * 4 * 4, dtype=np.uint8).reshape(2, 4, 4)
    return (
        bytes([0, 0, 0x08, 3]) + b"".join(int(d).to_bytes(4, "big") for d in images.shape) + images.tobytes()
    )


@FUZZ
@given(corrupt=corruption())
def test_corrupt_idx_files(tmp_path, corrupt):
    path = tmp_path / "f.idx"
    path.write_bytes(corrupt(_idx_bytes()))
    try:
        array = read_idx(path)
    except DatasetError:
        return
    # read_idx accepts only a file that is exactly its header and data: re-encoding gives it back
    code = {np.dtype(t): c for c, t in IDX_DTYPES.items()}[array.dtype.newbyteorder(">")]
    header = bytes([0, 0, code, array.ndim]) + b"".join(int(d).to_bytes(4, "big") for d in array.shape)
    assert header + array.astype(array.dtype.newbyteorder(">")).tobytes() == path.read_bytes()


@pytest.fixture(scope="module")
def checkpoint_bytes(tmp_path_factory):
    path = tmp_path_factory.mktemp("ck") / "checkpoint.pt"
    cfg = {"sizes": [8, 6, 3], "walk": "sobol", "num_paths": 8, "seed": 0}
    save_checkpoint(path, PathMLP(**cfg), cfg, dataset="toy")
    return path.read_bytes()


@FUZZ
@given(corrupt=corruption())
def test_corrupt_checkpoints(tmp_path, checkpoint_bytes, corrupt):
    path = tmp_path / "checkpoint.pt"
    path.write_bytes(corrupt(checkpoint_bytes))
    try:
        checkpoint = read_checkpoint(path)
    except ValueError:
        return
    assert "model_state" in checkpoint and "model_config" in checkpoint


@pytest.fixture(scope="module")
def onnx_bytes(tmp_path_factory):
    path = tmp_path_factory.mktemp("onnx") / "m.onnx"
    export_onnx(PathMLP((8, 6, 3), walk="dense"), path, "fp32")
    return path.read_bytes()


@FUZZ
@given(corrupt=corruption())
def test_corrupt_onnx_files(tmp_path, onnx_bytes, corrupt):
    path = tmp_path / "m.onnx"
    path.write_bytes(corrupt(onnx_bytes))
    try:
        session = OnnxClassifier(path)
        logits = session(np.full((2, session.in_features), 0.5, np.float32))
    except ValueError:
        return
    assert logits.shape == (2, 3) and np.isfinite(logits).all()


@FUZZ
@given(
    path=st.lists(
        st.sampled_from(["materials", "shapes", "camera", 0, 1, "white", "to_world", "radius", "origin"]),
        min_size=1,
        max_size=3,
    ),
    value=st.one_of(
        st.none(),
        st.booleans(),
        st.integers(-5, 5),
        st.floats(allow_nan=True),
        st.text(max_size=3),
        st.lists(st.floats(allow_nan=True), max_size=4),
        st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
    ),
)
def test_corrupt_scene_json(path, value):
    """Replace one value somewhere in the Cornell box's JSON: a SceneError or a valid scene."""
    d = json.loads(json.dumps(CORNELL_BOX))
    node = d
    for key in path[:-1]:
        try:
            node = node[key]
        except (KeyError, IndexError, TypeError):
            return
    try:
        node[path[-1]] = value
    except (TypeError, IndexError):
        return
    try:
        scene = scene_from_dict(d)
    except SceneError:
        return
    packed = pack(scene).tensors
    assert all(
        torch.isfinite(t).all() for t in packed.values() if torch.is_tensor(t) and t.is_floating_point()
    )


@pytest.fixture(scope="module")
def exr_bytes(tmp_path_factory):
    path = tmp_path_factory.mktemp("exr") / "a.exr"
    write_exr(path, np.random.default_rng(0).random((6, 5, 3)).astype(np.float32))
    return path.read_bytes()


@FUZZ
@given(corrupt=corruption())
def test_corrupt_exr_files(tmp_path, exr_bytes, corrupt):
    path = tmp_path / "a.exr"
    path.write_bytes(corrupt(exr_bytes))
    try:
        image = read_exr(path)
    except ValueError:
        return
    assert image.ndim == 3 and image.shape[-1] == 3 and np.isfinite(image).all()


def test_nan_weights_and_nan_pixels_are_named(tmp_path, onnx_bytes):
    """The targeted cases of the fuzzers above: a weight made NaN in an ONNX file, a NaN
    pixel in an EXR file."""
    import onnx
    from onnx import numpy_helper

    proto = onnx.load_from_string(onnx_bytes)
    init = next(i for i in proto.graph.initializer if i.data_type == onnx.TensorProto.FLOAT and i.dims)
    values = numpy_helper.to_array(init).copy()
    values.flat[0] = np.nan
    init.CopyFrom(numpy_helper.from_array(values, init.name))
    bad = tmp_path / "nan.onnx"
    bad.write_bytes(proto.SerializeToString())
    with pytest.raises(ValueError, match=f"initializer '{init.name}' holds 1 NaN/Inf"):
        OnnxClassifier(bad)
    import OpenEXR

    image = np.ones((4, 5, 3), np.float32)
    image[2, 3, 1] = np.nan  # another program's file (write_exr refuses NaN)
    OpenEXR.File({"type": OpenEXR.scanlineimage}, {"RGB": image}).write(str(tmp_path / "nan.exr"))
    with pytest.raises(ValueError, match="1 NaN/Inf RGB values, the first at row 2, column 3"):
        read_exr(tmp_path / "nan.exr")
    assert np.isnan(read_exr(tmp_path / "nan.exr", finite=False)[2, 3, 1])


def test_unloadable_checkpoints_never_advise_running_their_code(tmp_path):
    """torch's message for a file weights_only refuses advises weights_only=False (running
    the file's code): the loaders name the file and the error's kind instead."""
    from pathlib import PurePosixPath

    from rendering.denoise.train import load_checkpoint

    path = tmp_path / "odd.pt"
    torch.save({"kind": "mcnn-denoiser", "model": PurePosixPath("x")}, path)  # an object, not weights
    for load in (load_checkpoint, read_checkpoint):
        with pytest.raises(ValueError) as err:
            load(path)
        assert "not a readable" in str(err.value) and "weights_only" not in str(err.value)


# -- the rendering client's files: denoiser checkpoints and ONNX models, cached views --
@pytest.fixture(scope="module")
def denoiser_files(tmp_path_factory):
    from rendering.denoise.export import export_denoiser
    from rendering.denoise.model import Denoiser
    from rendering.denoise.train import DenoiserConfig
    from rendering.denoise.train import save_checkpoint as save_denoiser

    folder = tmp_path_factory.mktemp("denoiser")
    model = Denoiser(widths=(4, 6), density=0.5, seed=0)
    save_denoiser(model, DenoiserConfig(steps=1, widths=(4, 6)), 1, [0.5], folder / "ck.pt", 0.1)
    export_denoiser(model, folder / "d.onnx")
    return (folder / "ck.pt").read_bytes(), (folder / "d.onnx").read_bytes()


@FUZZ
@given(corrupt=corruption())
def test_corrupt_denoiser_checkpoints(tmp_path, denoiser_files, corrupt):
    from rendering.denoise.model import denoise_torch
    from rendering.denoise.train import DenoiserConfig, finished_checkpoint, load_checkpoint

    path = tmp_path / "ck.pt"
    path.write_bytes(corrupt(denoiser_files[0]))
    try:
        finished_checkpoint(path, DenoiserConfig(steps=1, widths=(4, 6)))  # what --resume reads first
        model = load_checkpoint(path)
    except ValueError:
        return
    image = np.full((4, 4, 3), 0.5, np.float32)
    out = denoise_torch(model, image, image, image)
    assert out.shape == (4, 4, 3) and np.isfinite(out).all()


@FUZZ
@given(corrupt=corruption())
def test_corrupt_denoiser_onnx_files(tmp_path, denoiser_files, corrupt):
    from rendering.denoise.export import OnnxDenoiser

    path = tmp_path / "d.onnx"
    path.write_bytes(corrupt(denoiser_files[1]))
    image = np.full((4, 4, 3), 0.5, np.float32)
    try:
        out = OnnxDenoiser(path)(image, image, image)
    except ValueError:
        return
    assert out.shape == (4, 4, 3) and np.isfinite(out).all()


@pytest.fixture(scope="module")
def cached_view(tmp_path_factory):
    from rendering.denoise.data import DataSpec, load_views

    patch = pytest.MonkeyPatch()
    patch.setenv("XDG_CACHE_HOME", str(tmp_path_factory.mktemp("cache")))
    spec = DataSpec(name="fuzz", views=1, size=8, input_spp=(2,), clean_spp=8)
    (view,) = load_views(spec, progress=False)
    path = spec.folder() / "view_00000.npz"
    yield spec, path, path.read_bytes(), view
    patch.undo()


@pytest.mark.slow
@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(corrupt=corruption())
def test_a_damaged_cached_view_is_rendered_again(cached_view, corrupt):
    """A view cache damaged on disk (a crash mid-copy, a full disk) is noticed, named in a
    warning and rendered again: the same view as before, never a traceback."""
    import warnings

    from rendering.denoise.data import load_views

    spec, path, good, view = cached_view
    damaged = corrupt(good)
    path.write_bytes(damaged)
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        (again,) = load_views(spec, progress=False)
    assert set(again) == set(view)
    for key in view:
        if key != "meta":
            np.testing.assert_array_equal(again[key], view[key])


@FUZZ
@given(corrupt=corruption())
def test_corrupt_partial_benchmark_results(tmp_path, corrupt):
    """`mcnn bench paths --resume` reads the partial accuracy_vs_paths.json of an earlier run:
    damaged, it is a clear error naming the file, never a traceback."""
    from mcnn.bench.paths import _finished_runs
    from mcnn.train import TrainConfig

    config = TrainConfig(epochs=1)
    run = {"walk": "sobol", "paths_per_input": 2, "seed": 0, "test_accuracy": 0.5, "nnz": 8, "density": 1.0}
    run.update(seconds_per_epoch=0.1, latency_ms_batch1=0.01, latency_ms_batch256=0.1)
    good = json.dumps(
        {"dataset": "toy", "sizes": [4, 2], "train_config": config.__dict__, "runs": [run]}
    ).encode()
    (tmp_path / "accuracy_vs_paths.json").write_bytes(corrupt(good))
    try:
        runs = _finished_runs(tmp_path, "toy", (4, 2), config)
    except ValueError:
        return
    from mcnn.bench.paths import _summarise

    assert isinstance(runs, list) and all(isinstance(r, dict) for r in runs)
    _summarise(runs)  # what the benchmark does with them


# -- the new arguments: random values for the render and denoise options ---------------
ARGUMENT_VALUES = st.one_of(
    st.integers(-3, 40).map(str),
    st.sampled_from(["0", "-1", "1e9", "inf", "-inf", "nan", "abc", "", "1.5", "0x10", "1e-300"]),
    st.text(alphabet="0123456789.-e", min_size=1, max_size=6),
)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    option=st.sampled_from(
        ["--spp", "--width", "--height", "--max-depth", "--rr-depth", "--seed", "--time-budget", "--sampler"]
    ),
    value=ARGUMENT_VALUES,
)
def test_random_render_arguments_end_in_a_render_or_a_clear_error(tmp_path, capsys, option, value):
    """Any value of a render option either renders (exit 0) or is refused with exit 2 and a
    message naming the option, never a traceback, and a refused run writes nothing."""
    from rendering.cli import main

    out = tmp_path / "r.exr"
    out.unlink(missing_ok=True)  # (tmp_path is shared by the examples)
    argv = ["render", "--scene", "door", "--width", "4", "--height", "4", "--spp", "1", "--no-progress"]
    argv += ["--max-depth", "2", "--out", str(out), "--overwrite", option, value]
    try:
        number = float(value)
    except ValueError:
        number = None
    limit = 2.0 if option == "--time-budget" else 16  # valid and merely long: not this test's business
    if number is not None and option != "--seed" and math.isfinite(number) and number > limit:
        return
    try:
        code = main(argv)
    except SystemExit as stop:  # argparse's own refusals
        code = stop.code
    err = capsys.readouterr().err
    assert code in (0, 2), err
    assert "Traceback" not in err
    if code == 2:
        assert option.lstrip("-").split("-")[0] in err or "argument" in err, err
        assert not out.exists()
    else:
        assert out.is_file()


@pytest.mark.slow
@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(tile=ARGUMENT_VALUES, threads=st.sampled_from(["1", "0", "-2", "x", "64"]))
def test_random_denoise_arguments_end_in_an_image_or_a_clear_error(tmp_path, capsys, tile, threads):
    """`mcnn-render denoise --tile / --threads` with random values (and an emission AOV):
    exit 0 with a finite image, or exit 2 naming the problem; never a traceback."""
    from rendering.cli import main

    rng = np.random.default_rng(0)
    for name in ("c", "a", "n", "e"):
        write_exr(tmp_path / f"{name}.exr", rng.random((8, 8, 3), dtype=np.float32))
    out = tmp_path / "d.exr"
    argv = ["denoise", "--in", str(tmp_path / "c.exr"), "--albedo", str(tmp_path / "a.exr")]
    argv += ["--normal", str(tmp_path / "n.exr"), "--emission", str(tmp_path / "e.exr")]
    argv += ["--out", str(out), "--tile", tile, "--threads", threads]
    try:
        code = main(argv)
    except SystemExit as stop:
        code = stop.code
    err = capsys.readouterr().err
    assert code in (0, 2) and "Traceback" not in err, err
    if code == 0:
        assert np.isfinite(read_exr(out)).all()


# -- the scene JSON's types: a value of the wrong type anywhere is a SceneError naming it ------------
def _leaves(node, path=()):
    """(path, value) of every number, string and list of numbers in a scene's JSON."""
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _leaves(v, (*path, k))
    elif isinstance(node, list) and node and not all(isinstance(x, (int, float)) for x in node):
        for i, v in enumerate(node):
            yield from _leaves(v, (*path, i))
    else:
        yield path, node


SCENE_LEAVES = [
    (path, value) for path, value in _leaves(json.loads(json.dumps(CORNELL_BOX))) if path[-1] != "name"
]


def _wrong_types(value):
    """Values of JSON types other than ``value``'s kind (a number, a name, a list of numbers)."""
    if isinstance(value, str):
        return st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.lists(st.text(max_size=2)),
                         st.dictionaries(st.text(max_size=2), st.integers(), max_size=2))  # fmt: skip
    if isinstance(value, list):
        return st.one_of(st.none(), st.booleans(), st.integers(), st.text(max_size=4),
                         st.lists(st.one_of(st.text(max_size=2), st.booleans(), st.none()), min_size=1),
                         st.dictionaries(st.text(max_size=2), st.integers(), max_size=2))  # fmt: skip
    return st.one_of(st.none(), st.booleans(), st.text(max_size=4), st.lists(st.integers(), max_size=3),
                     st.dictionaries(st.text(max_size=2), st.integers(), max_size=2))  # fmt: skip


@FUZZ
@given(data=st.data())
def test_scene_values_of_a_wrong_type_are_always_scene_errors(data):
    """Unlike ``test_corrupt_scene_json`` (a SceneError or a valid scene), a value of the wrong
    JSON type never loads: "reflectance": "010" rendered green, "vfov_degrees": true a 1-degree
    view, a list as a material name a TypeError."""
    path, value = data.draw(st.sampled_from(SCENE_LEAVES))
    d = json.loads(json.dumps(CORNELL_BOX))
    node = d
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = data.draw(_wrong_types(value))
    with pytest.raises(SceneError):
        scene_from_dict(d)


# -- the resumable partial results' values --------------------------------------------------------------
NUMBER = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-5, 10**6))


@FUZZ
@given(
    values=st.fixed_dictionaries(
        {k: NUMBER for k in ("test_accuracy", "nnz", "density", "seconds_per_epoch", "latency_ms_batch1")}
    ),
    walk=st.sampled_from(["sobol", "uniform", "dense", "sobol-block8", "sparselab-rigl", "nope", "Sobol"]),
    twice=st.booleans(),
)
def test_partial_results_are_taken_only_with_values_a_run_can_have(tmp_path, values, walk, twice):
    from mcnn.bench.paths import _finished_runs, _summarise
    from mcnn.train import TrainConfig

    config = TrainConfig(epochs=1)
    run = {"walk": walk, "paths_per_input": 2, "seed": 0, "latency_ms_batch256": 0.1, **values}
    runs = [run, dict(run)] if twice else [run]
    (tmp_path / "accuracy_vs_paths.json").write_text(
        json.dumps({"dataset": "toy", "sizes": [4, 2], "train_config": config.__dict__, "runs": runs})
    )
    try:
        taken = _finished_runs(tmp_path, "toy", (4, 2), config)
    except ValueError as err:
        assert "--resume:" in str(err)
        return
    assert not twice and walk in ("sobol", "uniform", "dense", "sobol-block8", "sparselab-rigl")
    r = taken[0]
    assert 0 <= r["test_accuracy"] <= 1 and 0 < r["density"] <= 1
    assert all(math.isfinite(r[k]) and r[k] >= 0 for k in values)
    _summarise(taken)
