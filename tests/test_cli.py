import json

import pytest

from mcnn.cli import main


def test_train_cli_and_resume(tmp_path, capsys):
    out = tmp_path / "run"
    args = [
        "train",
        "--dataset",
        "digits",
        "--sizes",
        "64,32,10",
        "--walk",
        "sobol",
        "--paths-per-input",
        "4",
        "--seed",
        "0",
        "--out",
        str(out),
        "--no-progress",
    ]
    assert main([*args, "--epochs", "1"]) == 0
    assert json.loads((out / "metrics.json").read_text())["epochs"] == 1
    assert main([*args, "--epochs", "2", "--resume"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["epochs"] == 2 and metrics["paths_per_input"] == 4
    assert "test accuracy" in capsys.readouterr().out


def test_train_cli_reports_bad_input(tmp_path, capsys):
    code = main(
        [
            "train",
            "--dataset",
            "digits",
            "--sizes",
            "784,10",
            "--epochs",
            "1",
            "--out",
            str(tmp_path),
            "--no-progress",
        ]
    )
    assert code == 2
    assert "--sizes starts with 784 inputs but digits images have 64 pixels" in capsys.readouterr().err
    code = main(
        [
            "train",
            "--dataset",
            "digits",
            "--sizes",
            "64,200,10",
            "--num-paths",
            "100",
            "--out",
            str(tmp_path),
            "--no-progress",
        ]
    )
    assert code == 2 and "cannot cover layer 1 of width 200" in capsys.readouterr().err


@pytest.mark.slow
def test_bench_paths_cli_writes_json_csv_png(tmp_path):
    code = main(
        [
            "bench",
            "paths",
            "--dataset",
            "digits",
            "--sizes",
            "64,64,10",
            "--paths-per-input",
            "2,8",
            "--walk",
            "sobol,uniform,dense",
            "--seeds",
            "2",
            "--epochs",
            "1",
            "--out",
            str(tmp_path),
            "--no-progress",
        ]
    )
    assert code == 0
    result = json.loads((tmp_path / "accuracy_vs_paths.json").read_text())
    assert {(r["walk"], r["paths_per_input"]) for r in result["summary"]} == {
        ("sobol", 2),
        ("sobol", 8),
        ("uniform", 2),
        ("uniform", 8),
        ("dense", None),
    }
    assert all(r["seeds"] == 2 for r in result["summary"])
    assert (tmp_path / "accuracy_vs_paths.csv").read_text().startswith("walk,paths_per_input")
    assert (tmp_path / "accuracy_vs_paths.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert result["complete"] is True


@pytest.mark.slow
def test_bench_paths_writes_each_configuration_and_resumes(tmp_path, monkeypatch, capsys):
    """An interrupted bench keeps what it finished (``complete`` false) and --resume runs
    only the rest, ending with the results of an uninterrupted run."""
    import mcnn.bench.paths as bench_paths

    argv = ["bench", "paths", "--dataset", "digits", "--sizes", "64,16,10", "--paths-per-input", "2,4"]
    argv += [
        "--walk",
        "sobol,uniform",
        "--seeds",
        "1",
        "--epochs",
        "1",
        "--out",
        str(tmp_path),
        "--no-progress",
    ]
    real_train, calls = bench_paths.train, []

    def train_then_stop(*args, **kw):
        if len(calls) == 2:
            raise KeyboardInterrupt  # the user stops the third configuration
        calls.append(1)
        return real_train(*args, **kw)

    monkeypatch.setattr(bench_paths, "train", train_then_stop)
    assert main(argv) == 130  # Ctrl-C: one line, no traceback
    assert "mcnn bench: interrupted; what was finished is kept" in capsys.readouterr().err
    partial = json.loads((tmp_path / "accuracy_vs_paths.json").read_text())
    assert partial["complete"] is False and len(partial["runs"]) == 2
    monkeypatch.setattr(bench_paths, "train", lambda *a, **kw: calls.append(2) or real_train(*a, **kw))
    assert main([*argv, "--resume"]) == 0
    final = json.loads((tmp_path / "accuracy_vs_paths.json").read_text())
    assert final["complete"] is True and len(final["runs"]) == 4 and calls.count(2) == 2
    assert final["runs"][:2] == partial["runs"]


def test_train_with_zero_epochs_is_bad_input(tmp_path, capsys):
    code = main(
        ["train", "--dataset", "digits", "--sizes", "64,32,10", "--epochs", "0", "--out", str(tmp_path / "r")]
    )
    assert code == 2 and "epochs=0" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_an_earlier_run_is_never_replaced_silently(tmp_path, capsys):
    out = tmp_path / "run"
    args = [
        "train",
        "--dataset",
        "digits",
        "--sizes",
        "64,32,10",
        "--epochs",
        "1",
        "--no-progress",
        "--out",
        str(out),
    ]
    assert main(args) == 0
    before = (out / "checkpoint.pt").read_bytes()
    assert main(args) == 2  # neither --resume nor --overwrite
    assert "already holds checkpoint.pt" in capsys.readouterr().err
    assert (out / "checkpoint.pt").read_bytes() == before
    assert main([*args, "--overwrite", "--seed", "1"]) == 0
    assert (out / "checkpoint.pt").read_bytes() != before
    (tmp_path / "file").write_text("x")
    assert main([*args[:-1], str(tmp_path / "file")]) == 2
    assert "is a file" in capsys.readouterr().err


def test_a_second_run_on_a_locked_directory_stops_at_once(tmp_path, capsys):
    from mcnn.files import OutputDirError, locked_output_dir

    out = tmp_path / "busy"
    with locked_output_dir(out):
        with pytest.raises(OutputDirError, match="in use by another mcnn run"):
            with locked_output_dir(out):
                pass
        args = ["train", "--dataset", "digits", "--sizes", "64,32,10", "--epochs", "1", "--out", str(out)]
        assert main([*args, "--no-progress"]) == 2
        assert "in use by another mcnn run" in capsys.readouterr().err
    with locked_output_dir(out):  # released when the first run ends
        pass


def test_bench_paths_with_no_seeds_writes_nothing(tmp_path, capsys):
    out = tmp_path / "bench"
    assert (
        main(["bench", "paths", "--dataset", "digits", "--seeds", "0", "--no-progress", "--out", str(out)])
        == 2
    )
    assert "at least one seed" in capsys.readouterr().err and not out.exists()


@pytest.mark.parametrize(
    "extra,match",
    [
        (["--sizes", "64,32,5"], "has 10 classes"),
        (["--paths-per-input", "inf"], "paths_per_input=inf"),
        (["--paths-per-input", "nan"], "paths_per_input=nan"),
    ],
)
def test_train_bad_values_end_in_exit_2(tmp_path, capsys, extra, match):
    args = ["train", "--dataset", "digits", "--sizes", "64,32,10", "--epochs", "1", "--no-progress"]
    assert main([*args, *extra, "--out", str(tmp_path / "r")]) == 2
    assert match in capsys.readouterr().err


def test_a_checkpoint_missing_keys_is_a_clear_error(tmp_path, capsys):
    import torch

    torch.save({"format": "mcnn-checkpoint-v1"}, tmp_path / "c.pt")
    assert main(["export", "--checkpoint", str(tmp_path / "c.pt"), "--out", str(tmp_path / "m.onnx")]) == 2
    assert "without model_config, model_state" in capsys.readouterr().err


def test_out_of_range_arguments_are_refused_by_the_parser(tmp_path, capsys):
    from rendering.cli import main as render_main

    base = ["train", "--dataset", "digits", "--sizes", "64,32,10", "--out", str(tmp_path / "r")]
    with pytest.raises(SystemExit) as err:
        main([*base, "--seed", str(2**70)])
    assert err.value.code == 2 and "a seed must lie in [0, 2^63)" in capsys.readouterr().err
    with pytest.raises(SystemExit) as err:
        main(["sample", "--checkpoint", "x.pt", "--paths", "5", "--finetune-epochs", "-1", "--out", "o"])
    assert err.value.code == 2 and "expected an integer >= 0" in capsys.readouterr().err
    # --guide-cell-size 0 is an error, not the default
    out = tmp_path / "g.exr"
    args = ["render", "--width", "4", "--height", "4", "--spp", "1", "--guiding", "q-learning"]
    assert render_main([*args, "--guide-cell-size", "0", "--no-progress", "--out", str(out)]) == 2
    assert "cell_size=0" in capsys.readouterr().err


MCNN_BAD = [
    (["train", "--dataset", "digits", "--sizes", "64,0,10", "--out", "{tmp}/t"], "width"),
    (["sample", "--checkpoint", "{tmp}/none.pt", "--paths", "9", "--out", "{tmp}/s"], "does not exist"),
    (["export", "--checkpoint", "{tmp}/none.pt", "--out", "{tmp}/m.onnx"], "does not exist"),
    (["bench", "paths", "--dataset", "digits", "--seeds", "0", "--out", "{tmp}/b"], "at least one seed"),
    (["bench", "sampling", "--dataset", "digits", "--architectures", "bogus", "--out", "{tmp}/b"], "bogus"),
    (["bench", "inference", "--dataset", "digits", "--out", "{tmp}/b"], "need 784"),
    (["bench", "scaling", "--widths", "0", "--accuracy-max-width", "0", "--out", "{tmp}/b"], "widths >= 16"),
    (["bench", "kernels", "--densities", "2", "--out", "{tmp}/b"], "(0, 1]"),
]
RENDER_BAD = [
    (["render", "--out", "{tmp}/r.png"], "expected a .exr"),
    (
        ["denoise", "--in", "{tmp}/n.exr", "--albedo", "a", "--normal", "n", "--out", "{tmp}/o.exr"],
        "no such EXR",
    ),
    (["train-denoiser", "--input-spp", "0", "--out", "{tmp}/td"], "positive integers"),
    (["bench", "convergence", "--scenes", "bogus", "--out", "{tmp}/b"], "scene 'bogus'"),
    (["bench", "guiding", "--spp", "0", "--out", "{tmp}/b"], "sample counts >= 1"),
    (["bench", "denoise", "--input-spp", "0", "--out", "{tmp}/b"], "positive integers"),
]


@pytest.mark.parametrize(
    "tool,argv,match", [("mcnn", *c) for c in MCNN_BAD] + [("mcnn-render", *c) for c in RENDER_BAD]
)
def test_every_command_answers_bad_input_with_exit_2_and_a_message(tool, argv, match, tmp_path, capsys):
    """The README's promise, command by command: exit 2, a message naming the value, nothing written."""
    from rendering.cli import main as render_main

    run = main if tool == "mcnn" else render_main
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    code = run(argv)
    err = capsys.readouterr().err
    assert code == 2 and match in err, err
    assert "Traceback" not in err
    assert not (tmp_path / "b").exists()


def test_out_under_a_file_is_a_clear_error(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    args = ["train", "--dataset", "digits", "--sizes", "64,32,10", "--epochs", "1", "--no-progress"]
    assert main([*args, "--out", str(tmp_path / "file" / "run")]) == 2
    assert "file is a file, not a directory" in capsys.readouterr().err


def test_train_denoiser_on_a_busy_out_stops_before_any_work(tmp_path, capsys):
    from mcnn.files import locked_output_dir
    from rendering.cli import main as render_main

    with locked_output_dir(tmp_path / "d"):
        assert (
            render_main(["train-denoiser", "--views", "1", "--out", str(tmp_path / "d"), "--no-progress"])
            == 2
        )
    assert "in use by another mcnn run" in capsys.readouterr().err


def test_render_out_that_cannot_be_written_fails_before_the_render(tmp_path, capsys):
    from rendering.cli import main as render_main

    (tmp_path / "file").write_text("x")
    assert render_main(["render", "--spp", "100000", "--out", str(tmp_path / "file" / "r.exr")]) == 2
    assert "cannot write into" in capsys.readouterr().err
    (tmp_path / "dir.exr").mkdir()
    assert render_main(["render", "--out", str(tmp_path / "dir.exr")]) == 2
    assert "is a directory" in capsys.readouterr().err


def test_a_full_disk_is_an_exit_2_message_and_the_last_checkpoint_stays(tmp_path, capsys, monkeypatch):
    import errno

    import mcnn.train

    out = tmp_path / "run"
    args = [
        "train",
        "--dataset",
        "digits",
        "--sizes",
        "64,32,10",
        "--epochs",
        "1",
        "--no-progress",
        "--out",
        str(out),
    ]
    assert main(args) == 0
    before = (out / "checkpoint.pt").read_bytes()

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(mcnn.train, "atomic_save", full)
    resume = [
        "train",
        "--dataset",
        "digits",
        "--sizes",
        "64,32,10",
        "--epochs",
        "2",
        "--resume",
        "--no-progress",
    ]
    assert main([*resume, "--out", str(out)]) == 2
    assert "No space left on device" in capsys.readouterr().err
    assert (out / "checkpoint.pt").read_bytes() == before


def test_a_world_size_that_is_no_integer_is_named(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("WORLD_SIZE", "abc")
    argv = ["train", "--dataset", "digits", "--sizes", "64,32,10", "--epochs", "1"]
    assert main([*argv, "--out", str(tmp_path / "r"), "--no-progress"]) == 2
    assert "WORLD_SIZE='abc': expected an integer" in capsys.readouterr().err
    assert not (tmp_path / "r" / "checkpoint.pt").exists()
