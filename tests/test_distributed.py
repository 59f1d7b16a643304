"""Runs across processes: two local ranks (gloo on 127.0.0.1) against one process."""

import json
import os
import subprocess
import sys
import time

import pytest
import torch

from mcnn.distributed import DistributedError, World, check_same, process_group, spawn
from rendering.image import read_exr

TRAIN = [
    "--dataset",
    "digits",
    "--sizes",
    "64,32,10",
    "--batch-size",
    "64",
    "--schedule",
    "constant",
    "--no-progress",
]
RENDER = ["render", "--scene", "cornell-box", "--width", "24", "--height", "16", "--no-progress"]


# A known, unfixed defect: now and then a rank of `mcnn train --nproc 2` aborts in a C++
# thread ("terminate called without an active exception", SIGABRT; 2 of about 10 fresh-clone
# runs of this suite, in test_two_ranks_train_like_one_process). A run that dies of exactly
# that is run once more; any other failure, or the abort twice, fails the test.
KNOWN_ABORT = "terminate called without an active exception"


def run(*argv: str) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", *argv]
    result = subprocess.run(command, capture_output=True, text=True, timeout=300)
    if result.returncode != 0 and KNOWN_ABORT in result.stderr:
        result = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    return result


def mcnn(*argv: str):
    return run("mcnn.cli", *argv)


def state(path) -> dict:
    return torch.load(path / "checkpoint.pt", weights_only=True)["model_state"]


def assert_same_weights(a: dict, b: dict, atol: float = 1e-6) -> None:
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], atol=atol, rtol=0, msg=key)


@pytest.mark.slow
def test_two_ranks_train_like_one_process(tmp_path):
    mcnn("train", *TRAIN, "--epochs", "1", "--out", str(tmp_path / "one"))
    mcnn("train", *TRAIN, "--epochs", "1", "--nproc", "2", "--out", str(tmp_path / "two"))
    assert_same_weights(state(tmp_path / "one"), state(tmp_path / "two"))  # 29 steps of Adam
    one = json.loads((tmp_path / "one" / "metrics.json").read_text())
    two = json.loads((tmp_path / "two" / "metrics.json").read_text())
    assert abs(one["test_accuracy"] - two["test_accuracy"]) <= 0.001
    assert one["world_size"] == 1 and two["world_size"] == 2
    assert len(two["rank_examples_per_second"]) == 2 and min(two["rank_examples_per_second"]) > 0
    # DDP all-reduces every gradient once per step: 4 bytes per weight and bias
    params = sum(v.numel() for k, v in state(tmp_path / "two").items() if k.endswith(("weight", "bias")))
    assert two["allreduce_bytes_per_step"] == 4 * params
    # a checkpoint of two ranks resumes in one, as if one process had trained all along
    mcnn("train", *TRAIN, "--epochs", "2", "--resume", "--out", str(tmp_path / "two"))
    mcnn("train", *TRAIN, "--epochs", "2", "--out", str(tmp_path / "straight"))
    assert_same_weights(state(tmp_path / "two"), state(tmp_path / "straight"))


@pytest.mark.slow
def test_two_ranks_render_the_one_process_image(tmp_path):
    run("rendering.cli", *RENDER, "--spp", "7", "--out", str(tmp_path / "one.exr"))
    run("rendering.cli", *RENDER, "--spp", "7", "--nproc", "2", "--out", str(tmp_path / "two.exr"))
    # the same float64 sums in another order; stored as float32 they agree exactly here
    one, two = read_exr(tmp_path / "one.exr"), read_exr(tmp_path / "two.exr")
    assert abs(one - two).max() <= 1e-6 * max(float(abs(one).max()), 1.0)
    stats = json.loads((tmp_path / "two.json").read_text())
    assert stats["world_size"] == 2 and stats["spp"] == 7
    assert not (tmp_path / "two.exr.probe").exists()


@pytest.mark.slow
def test_guided_render_merges_the_guide_across_ranks(tmp_path):
    guided = ["--guiding", "q-learning", "--guide-training-spp", "4", "--spp", "4", "--wavefront", "384"]
    run("rendering.cli", *RENDER, *guided, "--nproc", "2", "--out", str(tmp_path / "g.exr"))
    stats = json.loads((tmp_path / "g.json").read_text())["guiding"]
    assert stats["cells"] > 0 and stats["visits"] > 0 and stats["training"]["spp"] == 4


@pytest.mark.slow
def test_q_guide_is_the_same_on_both_ranks_after_merging(tmp_path):
    # the ranks trace different passes, so they learn from different records; after every
    # round's merge both hold the same cells, Q and visits, and the visits count both
    # ranks' records (more than either rank's own passes could give)
    spawn(2, _guided_rank, tmp_path)
    a, b = (torch.load(tmp_path / f"guide{r}.pt", weights_only=True) for r in range(2))
    assert torch.equal(a["keys"], b["keys"]) and a["keys"].numel() > 0
    torch.testing.assert_close(a["Q"], b["Q"], rtol=0, atol=0)
    torch.testing.assert_close(a["visits"], b["visits"], rtol=0, atol=0)
    assert float(a["visits"].sum()) > 12 * 8 * 2  # at least one segment per path of both ranks' passes


@pytest.mark.slow
def test_sd_tree_render_across_ranks_builds_the_one_process_guide(tmp_path):
    # every rank splats its records; the sums are merged after each round, so both ranks
    # build the one process's trees and render its image (to the float64 sums' order)
    guided = ["--guiding", "sd-tree", "--guide-spatial-threshold", "20", "--spp", "32"]
    run("rendering.cli", *RENDER, *guided, "--out", str(tmp_path / "one.exr"))
    run("rendering.cli", *RENDER, *guided, "--nproc", "2", "--out", str(tmp_path / "two.exr"))
    one, two = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("one", "two"))
    assert one["guiding"]["leaves"] == two["guiding"]["leaves"] > 6
    assert one["guiding"]["quadtree_nodes"] == two["guiding"]["quadtree_nodes"]
    assert [it["passes"] for it in one["iterations"]] == [it["passes"] for it in two["iterations"]]
    a, b = read_exr(tmp_path / "one.exr"), read_exr(tmp_path / "two.exr")
    assert abs(a - b).max() <= 1e-5 * max(float(abs(a).max()), 1.0)


# -- the building blocks, in spawned ranks (functions at module level, so spawn can pickle them)


def _sum_ranks(out_dir):
    with process_group(timeout=20) as world:
        value = world.all_reduce(torch.tensor([float(world.rank + 1)]))
        (out_dir / f"rank{world.rank}").write_text(str(float(value)))


def _guided_rank(out_dir):
    """A Q-guided render on this rank; saves the rank's guide tables."""
    from rendering import RenderSettings, builtin_scene, make_guide, render

    with process_group(timeout=60) as world:
        scene = builtin_scene("cornell-box")
        guide = make_guide("q-learning", scene)
        render(
            scene,
            RenderSettings(width=12, height=8, spp=4, core="torch", wavefront=96),
            guide=guide,
            world=world,
        )
        torch.save(
            {"keys": guide.keys, "Q": guide.Q, "visits": guide.visits}, out_dir / f"guide{world.rank}.pt"
        )


def _different_models(out_dir):
    from mcnn import PathMLP

    with process_group(timeout=20) as world:
        model = PathMLP([16, 8, 4], paths_per_input=2, seed=world.rank)  # a mistake: seed per rank
        check_same(world, list(model.state_dict().values()), "the model")


def _one_rank_dies(out_dir):
    with process_group(timeout=20) as world:
        world.barrier()
        if world.rank == 1:
            os._exit(3)
        time.sleep(0.5)
        world.all_reduce(torch.ones(1))


def _one_rank_hangs(out_dir):
    with process_group(timeout=2) as world:
        if world.rank == 1:
            time.sleep(120)
        world.all_reduce(torch.ones(1))


@pytest.mark.slow
def test_spawned_ranks_reduce(tmp_path):
    spawn(2, _sum_ranks, tmp_path)
    assert [(tmp_path / f"rank{r}").read_text() for r in range(2)] == ["3.0", "3.0"]


@pytest.mark.slow
def test_ranks_with_different_models_are_refused(tmp_path):
    with pytest.raises(DistributedError, match="the model differs between rank 0 and rank"):
        spawn(2, _different_models, tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("failure", [_one_rank_dies, _one_rank_hangs])
def test_a_dead_or_hung_rank_stops_the_run(tmp_path, failure):
    t0 = time.perf_counter()
    with pytest.raises(DistributedError, match="the other ranks were stopped"):
        spawn(2, failure, tmp_path)
    assert time.perf_counter() - t0 < 60  # an error, not a hang


@pytest.mark.slow
def test_training_rank_that_fails_leaves_the_checkpoint_readable(tmp_path):
    out = tmp_path / "run"
    mcnn("train", *TRAIN, "--epochs", "1", "--nproc", "2", "--out", str(out))
    before = state(out)
    bad = subprocess.run(
        [sys.executable, "-m", "mcnn.cli", "train", *TRAIN, "--epochs", "2", "--resume", "--lr", "1"]
        + ["--nproc", "2", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert bad.returncode == 2 and "lr 0.003 -> 1.0 differ" in bad.stderr
    assert "failed first" in bad.stderr
    assert_same_weights(state(out), before, atol=0)


def test_world_shards_cover_each_batch_once():
    batch = torch.arange(13)
    shards = [World(r, 3).shard(batch) for r in range(3)]
    assert torch.equal(torch.cat(shards), batch) and [s.numel() for s in shards] == [5, 4, 4]


def test_nproc_inside_torchrun_world_is_refused(tmp_path, monkeypatch):
    from mcnn.cli import main

    monkeypatch.setenv("WORLD_SIZE", "4")
    assert main(["train", *TRAIN, "--nproc", "2", "--out", str(tmp_path / "x")]) == 2


@pytest.mark.parametrize(
    "env, timeout, message",
    [
        ({"WORLD_SIZE": "abc"}, 30.0, "WORLD_SIZE='abc': expected an integer"),
        ({"WORLD_SIZE": "2", "RANK": "5"}, 30.0, "RANK=5: expected 0 <= RANK < WORLD_SIZE=2"),
        (
            {"WORLD_SIZE": "2", "RANK": "0"},
            float("inf"),
            "timeout=inf: a collective needs a number of seconds",
        ),
    ],
)
def test_bad_rank_environment_is_a_clear_error(monkeypatch, env, timeout, message):
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    with pytest.raises(ValueError, match=message):
        with process_group(timeout=timeout):
            pass
