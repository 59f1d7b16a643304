import json

import pytest
import torch

from mcnn.data import ArrayDataset, load_dataset
from mcnn.train import NonFiniteLossError, TrainConfig, build_model, load_checkpoint, train


@pytest.fixture(scope="module")
def digits():
    return load_dataset("digits")


def config_for(walk="sobol"):
    return {
        "sizes": [64, 32, 10],
        "walk": walk,
        "paths_per_input": None if walk == "dense" else 4,
        "seed": 0,
        "input_mean": 0.3,
        "input_std": 0.4,
    }


def test_training_learns_and_writes_outputs(digits, tmp_path):
    train_set, test_set = digits
    cfg = config_for()
    metrics = train(
        build_model(cfg),
        train_set,
        test_set,
        TrainConfig(epochs=5, lr=3e-2, batch_size=64),
        out_dir=tmp_path,
        model_config=cfg,
        dataset="digits",
    )
    assert metrics["test_accuracy"] > 0.88
    written = json.loads((tmp_path / "metrics.json").read_text())
    for key in (
        "test_accuracy",
        "nnz",
        "dense_nnz",
        "density",
        "train_seconds",
        "epochs",
        "walk",
        "paths_per_input",
        "seed",
    ):
        assert key in written
    assert written["epochs"] == 5 and written["walk"] == "sobol" and written["nnz"] < written["dense_nnz"]
    model, checkpoint = load_checkpoint(tmp_path / "checkpoint.pt")
    assert checkpoint["epoch"] == 5
    assert not list(tmp_path.glob("*.tmp"))


def test_resume_reaches_the_same_weights(digits, tmp_path):
    train_set, test_set = digits
    cfg = config_for()
    straight = build_model(cfg)
    train(straight, train_set, test_set, TrainConfig(epochs=3), model_config=cfg)
    interrupted = build_model(cfg)
    steps_per_epoch = -(-len(train_set) // TrainConfig().batch_size)
    calls = {"n": 0}

    def interrupt(module, inputs, output):  # Ctrl-C in the middle of epoch 2
        calls["n"] += 1
        if calls["n"] > steps_per_epoch + 5:
            raise KeyboardInterrupt

    interrupted.register_forward_hook(interrupt)
    with pytest.raises(KeyboardInterrupt):
        train(interrupted, train_set, test_set, TrainConfig(epochs=3), out_dir=tmp_path, model_config=cfg)
    assert load_checkpoint(tmp_path / "checkpoint.pt")[1]["epoch"] == 1
    resumed = build_model(cfg)
    metrics = train(
        resumed, train_set, test_set, TrainConfig(epochs=3), out_dir=tmp_path, resume=True, model_config=cfg
    )
    assert metrics["epochs"] == 3
    for a, b in zip(straight.state_dict().values(), resumed.state_dict().values()):
        assert torch.equal(a, b)


def test_resume_with_other_config_is_refused(digits, tmp_path):
    train_set, test_set = digits
    cfg = config_for()
    train(build_model(cfg), train_set, test_set, TrainConfig(epochs=1), out_dir=tmp_path, model_config=cfg)
    other = {**cfg, "seed": 1}
    with pytest.raises(ValueError, match="trained with model config"):
        train(
            build_model(other),
            train_set,
            test_set,
            TrainConfig(epochs=2),
            out_dir=tmp_path,
            resume=True,
            model_config=other,
        )


def test_non_finite_loss_stops_and_keeps_last_checkpoint(digits, tmp_path):
    train_set, test_set = digits
    cfg = config_for("dense")
    model = build_model(cfg)
    train(model, train_set, test_set, TrainConfig(epochs=1), out_dir=tmp_path, model_config=cfg)
    before = (tmp_path / "checkpoint.pt").read_bytes()
    calls = {"n": 0}

    def poison(module, inputs, output):
        calls["n"] += 1
        return output * float("nan") if calls["n"] > 3 else output

    model.register_forward_hook(poison)
    with pytest.raises(NonFiniteLossError, match="epoch 2, batch 3"):
        train(
            model, train_set, test_set, TrainConfig(epochs=2), out_dir=tmp_path, resume=True, model_config=cfg
        )
    assert (tmp_path / "checkpoint.pt").read_bytes() == before
    assert load_checkpoint(tmp_path / "checkpoint.pt")[1]["epoch"] == 1


def test_nan_inputs_are_rejected_with_index(digits):
    train_set, test_set = digits
    images = train_set.images.clone()
    images[17, 3] = float("inf")
    bad = ArrayDataset(images, train_set.labels, 10, "digits")
    with pytest.raises(ValueError, match="first at index 17"):
        train(build_model(config_for()), bad, test_set, TrainConfig(epochs=1))


def test_bad_config_and_checkpoint(tmp_path):
    with pytest.raises(ValueError, match="lr=0"):
        TrainConfig(lr=0)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        load_checkpoint(tmp_path / "junk.pt")
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "missing.pt")


def test_a_malicious_checkpoint_is_refused_without_running_code(tmp_path):
    """torch.load(weights_only=True): a pickle that would run a command is rejected."""

    from mcnn.train import read_checkpoint

    marker = tmp_path / "pwned"

    class Exploit:
        def __reduce__(self):
            import os

            return (os.system, (f"touch {marker}",))

    bad = tmp_path / "checkpoint.pt"
    torch.save({"format": "mcnn-checkpoint-v1", "payload": Exploit()}, bad)
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        read_checkpoint(bad)
    assert not marker.exists()


def test_resume_refuses_a_new_lr_and_inf_lr_is_rejected(digits, tmp_path):
    train_set, test_set = digits
    cfg = config_for()
    train(build_model(cfg), train_set, test_set, TrainConfig(epochs=1), out_dir=tmp_path, model_config=cfg)
    with pytest.raises(ValueError, match=r"lr 0.003 -> 0.0001 differ"):
        train(
            build_model(cfg),
            train_set,
            test_set,
            TrainConfig(epochs=2, lr=1e-4),
            out_dir=tmp_path,
            resume=True,
            model_config=cfg,
        )
    with pytest.raises(ValueError, match="finite number > 0"):
        TrainConfig(lr=float("inf"))


def test_a_checkpoint_is_written_only_with_finite_weights(digits, tmp_path):
    """The epoch's last step makes the weights NaN while every loss was finite: the
    loss check cannot see it, the weight check before the checkpoint does."""
    train_set, test_set = digits
    cfg = config_for("dense")
    model = build_model(cfg)
    train(model, train_set, test_set, TrainConfig(epochs=1), out_dir=tmp_path, model_config=cfg)
    before = (tmp_path / "checkpoint.pt").read_bytes()
    steps = -(-len(train_set) // TrainConfig().batch_size)
    calls = {"n": 0}

    def poison_last_step(grad):
        calls["n"] += 1
        return torch.full_like(grad, float("nan")) if calls["n"] == steps else grad

    model.layers[0].weight.register_hook(poison_last_step)
    with pytest.raises(NonFiniteLossError, match="parameter layers.0.weight holds NaN"):
        train(
            model, train_set, test_set, TrainConfig(epochs=2), out_dir=tmp_path, resume=True, model_config=cfg
        )
    assert (tmp_path / "checkpoint.pt").read_bytes() == before


def test_resume_with_another_optimizer_is_refused_not_a_key_error(digits, tmp_path):
    train_set, test_set = digits
    cfg = config_for()
    train(build_model(cfg), train_set, test_set, TrainConfig(epochs=1), out_dir=tmp_path, model_config=cfg)
    with pytest.raises(ValueError, match="optimizer 'adam' -> 'sgd' differ"):
        train(
            build_model(cfg),
            train_set,
            test_set,
            TrainConfig(epochs=2, optimizer="sgd"),
            out_dir=tmp_path,
            resume=True,
            model_config=cfg,
        )
