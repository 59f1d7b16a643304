"""Accuracy of path networks against paths per input, next to the dense baseline.

Test accuracy (mean and std over seeds) against paths per input, with nnz, training
seconds per epoch and inference latency (batch 1 and 256), after Keller (SIGGRAPH
2018) and Keller & Van keirsbilck (MCQMC 2020). Block walks (``blocks``: block sizes
B, rows ``sobol-block{B}``) run at the nnz of each neuron row: k paths per input stand
for P = k n_0 / B^2 block paths (at least the widest layer's block count), each edge
a dense B x B block, so a block row and the neuron row of the same k hold about the
same number of weights (the rows report the exact nnz).

Peers (``peers``: packages of ``mcnn.bench.peers``, e.g. ``("sparselab", "rigl")``)
get rows beside each Sobol' row (paths per input k, seed s): SparseLab Static / SET /
RigL and rigl-torch RigL with the per-layer nnz of that Sobol' net, trained on the same
data, epochs, optimizer, schedule and shuffling seed. A peer whose package does not
import is left out; the result's ``peers_skipped`` says why.
"""

from __future__ import annotations

import statistics
from pathlib import Path

from tqdm.auto import tqdm

from ..blocks import block_widths
from ..files import atomic_save_figure, atomic_write_csv, atomic_write_json
from ..models import build_model
from ..train import TrainConfig, train
from .common import inference_latency, machine_info, pyplot
from .peers import available_peers, peer_model


def accuracy_vs_paths(
    train_set,
    test_set,
    *,
    dataset: str,
    sizes=(784, 300, 300, 10),
    paths_per_input=(10, 20, 50, 100, 200, 300),
    walks=("sobol", "uniform", "dense"),
    blocks=(),
    seeds: int = 3,
    config: TrainConfig | None = None,
    out_dir="runs/bench-paths",
    progress: bool = True,
    command: str = "",
    resume: bool = False,
    peers=(),
) -> dict:
    """Train every (walk, paths per input, seed) and write accuracy_vs_paths.{json,csv,png}.

    The results are written after every configuration (``"complete": false`` until the
    last), so an interrupted run keeps what it finished; ``resume`` reads them back and
    skips the configurations already done (same dataset, sizes and training settings)."""
    if seeds < 1 or not walks or not paths_per_input:
        raise ValueError(
            f"seeds={seeds}, walks={list(walks)}, paths_per_input={list(paths_per_input)}: need at least "
            "one seed, one walk and one paths-per-input value (nothing was run or written)"
        )
    config = config or TrainConfig()
    mean, std = float(train_set.images.mean()), float(train_set.images.std())
    jobs = [
        (walk, None if walk == "dense" else k, seed, None)
        for seed in range(seeds)
        for walk in walks
        for k in ([None] if walk == "dense" else paths_per_input)
    ]
    jobs += [("sobol", k, seed, b) for seed in range(seeds) for b in blocks for k in paths_per_input]
    peer_rows, skipped = available_peers(peers)
    jobs += [(peer, k, seed, None) for seed in range(seeds) for peer in peer_rows for k in paths_per_input]
    jobs.sort(key=lambda job: job[2])  # seed by seed: a run stopped early has every row's first seeds
    out_dir = Path(out_dir)
    runs = _finished_runs(out_dir, dataset, sizes, config) if resume else []
    done = {(r["walk"], r["paths_per_input"], r["seed"]) for r in runs}
    for walk, k, seed, block in tqdm(jobs, desc="bench paths", disable=not progress):
        if ((walk if block is None else f"{walk}-block{block}"), k, seed) in done:
            continue
        model_config = {
            "sizes": list(sizes),
            "walk": "sobol" if walk in peer_rows else walk,
            "seed": seed,
            "input_mean": mean,
            "input_std": std,
        }
        if walk in peer_rows:  # at the per-layer nnz of the Sobol' net of the same k and seed
            model_config["paths_per_input"] = k
            reference = build_model(model_config)
            layer_nnz = [layer.nnz for layer in reference.layers]
            model = peer_model(walk, sizes, layer_nnz, seed, mean, std)
            model_config = None
        elif block is None:
            model_config["paths_per_input"] = k
        else:  # the nnz of k neuron paths per input: P = k n_0 / B^2 block paths
            widest = max(block_widths(sizes, block))
            model_config.update(block=block, num_paths=max(round(k * sizes[0] / block**2), widest))
        if model_config is not None:
            model = build_model(model_config)
        cfg = TrainConfig(**{**config.__dict__, "seed": seed, "progress": False})
        metrics = train(
            model, train_set, test_set, cfg, model_config=model_config, dataset=dataset,
            sparse_step=getattr(model, "sparse_step", None),
        )  # fmt: skip
        runs.append(
            {
                "walk": walk if block is None else f"{walk}-block{block}",
                "block": block,
                "paths_per_input": k,
                "seed": seed,
                "num_paths": model.paths.num_paths if getattr(model, "paths", None) is not None else None,
                "test_accuracy": metrics["test_accuracy"],
                "nnz": metrics["nnz"],
                "density": metrics["density"],
                "seconds_per_epoch": metrics["train_seconds"] / max(metrics["epochs"], 1),
                "latency_ms_batch1": inference_latency(model, sizes[0], 1, 300),
                "latency_ms_batch256": inference_latency(model, sizes[0], 256, 50),
                "kernels": [layer["kernel"] for layer in metrics["layers"]],
            }
        )
        _write(runs, False, dataset, sizes, seeds, config, command, out_dir, skipped)
    return _write(runs, True, dataset, sizes, seeds, config, command, out_dir, skipped)


def _finished_runs(out_dir: Path, dataset: str, sizes, config: TrainConfig) -> list[dict]:
    """The runs of an earlier (possibly interrupted) benchmark in ``out_dir``, if it ran the
    same dataset, sizes and training settings; else an error naming what differs."""
    import json

    path = out_dir / "accuracy_vs_paths.json"
    if not path.is_file():
        return []
    fix = "delete it to start over, or give another --out"
    try:
        earlier = json.loads(path.read_text())
    except (UnicodeDecodeError, ValueError) as err:
        raise ValueError(
            f"--resume: {path} is not readable JSON ({type(err).__name__}; damaged?): {fix}"
        ) from None
    runs = earlier.get("runs", []) if isinstance(earlier, dict) else None
    numbers = {k: (int, float) for k in RUN_NUMBERS}
    if not isinstance(runs, list) or not all(
        isinstance(r, dict)
        and isinstance(r.get("walk"), str)
        and isinstance(r.get("seed"), int)
        and (r.get("paths_per_input") is None or isinstance(r.get("paths_per_input"), (int, float)))
        and all(isinstance(r.get(k), t) and not isinstance(r.get(k), bool) for k, t in numbers.items())
        for r in runs
    ):
        raise ValueError(f"--resume: {path} does not hold a list of benchmark runs (damaged?): {fix}")
    _check_run_values(path, runs, fix)
    mine = {"dataset": dataset, "sizes": list(sizes), "train_config": config.__dict__}
    for key, value in mine.items():
        if json.loads(json.dumps(earlier.get(key))) != json.loads(json.dumps(value)):
            raise ValueError(
                f"--resume: {path} was run with {key}={earlier.get(key)!r}, this run has {value!r}; "
                "give the same settings or another --out"
            )
    return list(runs)


def _check_run_values(path: Path, runs: list[dict], fix: str) -> None:
    """Each earlier run holds values a finished run can have (an accuracy in [0, 1], a
    density in (0, 1], finite non-negative times and counts, a known walk) and names a
    (walk, paths per input, seed) no other run names: else an error naming the run."""
    import math

    from ..paths import WALKS
    from .peers import PEERS

    walks = {*WALKS, "dense", *PEERS}
    seen: dict = {}
    for index, r in enumerate(runs):
        where = f"--resume: {path}, run {index} ({r['walk']}, k={r.get('paths_per_input')}, seed {r['seed']})"
        walk = r["walk"].split("-block")[0]  # sobol-block16: a block walk's row
        if walk not in walks:
            raise ValueError(
                f"{where}: unknown walk {r['walk']!r} (expected one of {', '.join(sorted(walks))}): {fix}"
            )
        bad = [k for k in RUN_NUMBERS if not math.isfinite(r[k]) or r[k] < 0]
        if not 0 <= r["test_accuracy"] <= 1:
            bad.append("test_accuracy")
        if not 0 < r["density"] <= 1:
            bad.append("density")
        if bad:
            values = ", ".join(f"{k}={r[k]!r}" for k in dict.fromkeys(bad))
            raise ValueError(f"{where}: {values} is no value a finished run has (damaged?): {fix}")
        key = (r["walk"], r.get("paths_per_input"), r["seed"])
        if key in seen:
            raise ValueError(
                f"{where}: the same configuration as run {seen[key]} (it would count as two seeds): {fix}"
            )
        seen[key] = index


# the numbers every finished run records (what the summary averages)
RUN_NUMBERS = (
    "test_accuracy",
    "nnz",
    "density",
    "seconds_per_epoch",
    "latency_ms_batch1",
    "latency_ms_batch256",
)


def _write(runs, complete: bool, dataset, sizes, seeds, config, command, out_dir: Path, skipped=()) -> dict:
    summary = _summarise(runs)
    result = {
        "benchmark": "accuracy_vs_paths",
        "command": command,
        "dataset": dataset,
        "sizes": list(sizes),
        "seeds": seeds,
        "train_config": config.__dict__,
        "machine": machine_info(),
        "complete": complete,
        "peers_skipped": list(skipped),
        "summary": summary,
        "runs": runs,
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(result, out_dir / "accuracy_vs_paths.json")
    atomic_write_csv(summary, out_dir / "accuracy_vs_paths.csv")
    _plot_accuracy_vs_paths(summary, dataset, sizes, out_dir / "accuracy_vs_paths.png")
    return result


def _summarise(runs: list[dict]) -> list[dict]:
    groups: dict = {}
    for run in runs:
        groups.setdefault((run["walk"], run["paths_per_input"]), []).append(run)
    rows = []
    for (walk, k), group in groups.items():
        acc = [r["test_accuracy"] for r in group]
        rows.append(
            {
                "walk": walk,
                "paths_per_input": k,
                "seeds": len(group),
                "accuracy_mean": statistics.fmean(acc),
                "accuracy_std": statistics.stdev(acc) if len(acc) > 1 else 0.0,
                "nnz": round(statistics.fmean(r["nnz"] for r in group)),
                "density": statistics.fmean(r["density"] for r in group),
                "seconds_per_epoch": statistics.median(r["seconds_per_epoch"] for r in group),
                "latency_ms_batch1": statistics.median(r["latency_ms_batch1"] for r in group),
                "latency_ms_batch256": statistics.median(r["latency_ms_batch256"] for r in group),
            }
        )
    return rows


def _plot_accuracy_vs_paths(summary, dataset, sizes, path: Path) -> None:
    plt = pyplot()
    fig, (ax_paths, ax_time) = plt.subplots(1, 2, figsize=(11, 4.2))
    for walk in dict.fromkeys(r["walk"] for r in summary):
        rows = sorted((r for r in summary if r["walk"] == walk), key=lambda r: r["paths_per_input"] or 0)
        acc = [100 * r["accuracy_mean"] for r in rows]
        err = [100 * r["accuracy_std"] for r in rows]
        secs = [r["seconds_per_epoch"] for r in rows]
        if walk == "dense":
            ax_paths.axhline(acc[0], color="k", ls="--", label=f"dense ({acc[0]:.2f} %)")
            ax_paths.axhspan(acc[0] - err[0], acc[0] + err[0], color="k", alpha=0.1)
            ax_time.errorbar(secs, acc, yerr=err, fmt="ks", label="dense")
            continue
        ks = [r["paths_per_input"] for r in rows]
        kept = [100 * r["density"] for r in rows]  # block rows: k stands for the nnz of k neuron paths
        ax_paths.errorbar(kept, acc, yerr=err, marker="o", capsize=3, label=walk)
        ax_time.errorbar(secs, acc, yerr=err, marker="o", capsize=3, label=walk)
        for k, s, a in zip(ks, secs, acc):
            ax_time.annotate(str(k), (s, a), textcoords="offset points", xytext=(3, -10), fontsize=7)
    ax_paths.set_xscale("log")
    ax_paths.set_xticks([5, 10, 20, 50, 100], ["5", "10", "20", "50", "100"])
    ax_paths.xaxis.set_minor_formatter(plt.NullFormatter())
    ax_paths.set_xlabel("weights kept (% of dense)")
    ax_time.set_xlabel("training seconds per epoch (median)")
    for ax in (ax_paths, ax_time):
        ax.set_ylabel("test accuracy (%)")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(f"{dataset}, {'/'.join(map(str, sizes))}: accuracy against paths and time")
    atomic_save_figure(fig, path)
    plt.close(fig)
