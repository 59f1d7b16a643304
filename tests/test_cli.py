import json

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


def test_train_with_zero_epochs_is_bad_input(tmp_path, capsys):
    code = main(
        ["train", "--dataset", "digits", "--sizes", "64,32,10", "--epochs", "0", "--out", str(tmp_path / "r")]
    )
    assert code == 2 and "epochs=0" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()
