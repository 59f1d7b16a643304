"""Training loop: Adam or SGD, evaluation, atomic per-epoch checkpoints, exact resume.

Determinism: the model is built from its seed (paths and initial weights), and
epoch e shuffles with a generator seeded by (config.seed, e), so a run resumed from
the checkpoint of epoch k reaches the same final weights as an uninterrupted run.
A non-finite loss stops training with NonFiniteLossError; the checkpoint of the
last completed epoch stays untouched (checkpoints are written to a temp file in the
same directory, then renamed over the old one).

Across processes (``mcnn.distributed``): every rank builds the same model from the
seed (checked by a hash before training), takes its shard of each global batch, and
DistributedDataParallel averages the gradients with loss = (size / B) * (sum of the
shard's losses), so every step equals one process's step on the same B examples.
Rank 0 alone writes checkpoints and metrics; a checkpoint resumes with any number of
ranks.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn
from tqdm.auto import tqdm

from .data import ArrayDataset
from .distributed import World, check_same, current_world
from .files import atomic_save, atomic_write_json, check_output_dir, load_torch_file, locked_output_dir
from .layers import SparseLinear
from .models import build_model
from .qmc import SALT_EPOCH_SHUFFLE, derive_seed
from .topology import fan_statistics

CHECKPOINT_FORMAT = "mcnn-checkpoint-v1"


class NonFiniteLossError(RuntimeError):
    """The training loss became NaN or Inf."""


@dataclass
class TrainConfig:
    epochs: int = 10  # passes over the training set
    batch_size: int = 128  # examples per optimizer step
    lr: float = 3e-3  # Adam step size (SGD: learning rate); peak of the schedule
    optimizer: str = "adam"  # "adam" or "sgd" (momentum 0.9)
    schedule: str = "cosine"  # "cosine": lr decays to 0 over all steps; "constant"
    weight_decay: float = 0.0  # L2 penalty passed to the optimizer
    seed: int = 0  # shuffling order; the model's own seed is in its config
    eval_batch_size: int = 1000  # examples per evaluation forward pass
    progress: bool = False  # tqdm bars over batches

    def __post_init__(self):
        if self.epochs < 1 or self.batch_size < 1 or self.eval_batch_size < 1:
            raise ValueError(
                f"epochs={self.epochs}, batch_size={self.batch_size}, "
                f"eval_batch_size={self.eval_batch_size}: each must be >= 1"
            )
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr={self.lr}: the learning rate must be a finite number > 0")
        if self.optimizer not in ("adam", "sgd"):
            raise ValueError(f"optimizer={self.optimizer!r}: expected 'adam' or 'sgd'")
        if self.schedule not in ("cosine", "constant"):
            raise ValueError(f"schedule={self.schedule!r}: expected 'cosine' or 'constant'")


def make_optimizer(model: nn.Module, config: TrainConfig) -> torch.optim.Optimizer:
    """Adam or SGD over the parameters that require gradients (frozen ones are left out)."""
    params = [p for p in model.parameters() if p.requires_grad]
    if config.optimizer == "adam":
        return torch.optim.Adam(params, lr=config.lr, weight_decay=config.weight_decay)
    return torch.optim.SGD(params, lr=config.lr, momentum=0.9, weight_decay=config.weight_decay)


def make_scheduler(optimizer, config: TrainConfig, steps_per_epoch: int):
    """Per-step lr factor: 0.5 (1 + cos(pi t / T)) over T = epochs * steps, or constant."""
    total = max(config.epochs * steps_per_epoch, 1)
    if config.schedule == "constant":
        return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1.0)
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: 0.5 * (1.0 + math.cos(math.pi * min(step, total) / total))
    )


def save_checkpoint(
    path,
    model: nn.Module,
    model_config: dict | None,
    *,
    dataset: str | None,
    epoch: int = 0,
    history: list | None = None,
    **extra,
) -> Path:
    """Write an mcnn checkpoint atomically: what ``load_checkpoint`` rebuilds the model from.

    Holds ``format``, ``model_config`` (see ``models.build_model``), ``model_state``,
    ``epoch``, ``history``, ``dataset`` and any ``extra`` entries (optimizer and
    scheduler state of a training run, the sampling options of a sampled model).
    """
    path = Path(path)
    atomic_save(
        {
            "format": CHECKPOINT_FORMAT,
            "model_config": model_config,
            "model_state": model.state_dict(),
            "epoch": epoch,
            "history": history or [],
            "dataset": dataset,
            **extra,
        },
        path,
    )
    return path


def read_checkpoint(path) -> dict:
    """The validated checkpoint dict at ``path`` (no model is built)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    checkpoint = load_torch_file(path, "checkpoint")
    if not isinstance(checkpoint, dict) or checkpoint.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not an mcnn checkpoint (expected format {CHECKPOINT_FORMAT})")
    missing = [k for k in ("model_config", "model_state") if k not in checkpoint]
    if missing:
        raise ValueError(
            f"{path}: an mcnn checkpoint without {', '.join(missing)}; it cannot rebuild a model"
        )
    return checkpoint


def load_checkpoint(path) -> tuple[nn.Module, dict]:
    """Rebuild the model of a checkpoint and load its weights."""
    checkpoint = read_checkpoint(path)
    model = build_model(checkpoint["model_config"])
    model.load_state_dict(checkpoint["model_state"])
    return model, checkpoint


# What a resumed run must share with the checkpoint's: the optimizer and scheduler
# state continue from the file, so a new lr, batch size, optimizer, schedule, weight
# decay or shuffling seed would be written into metrics.json without taking effect.
# ``epochs`` may change: the schedule then runs from the current step as if it had
# been planned for the new length (cosine: lr = 0.5 (1 + cos(pi t / T_new))).
RESUME_FIXED = ("batch_size", "lr", "optimizer", "schedule", "weight_decay", "seed")


def _check_resumable(path: Path, checkpoint: dict, config: TrainConfig) -> None:
    saved = checkpoint.get("train_config") or {}
    changed = {
        k: (saved[k], getattr(config, k))
        for k in RESUME_FIXED
        if k in saved and saved[k] != getattr(config, k)
    }
    done, planned = int(checkpoint.get("epoch", 0)), saved.get("epochs", config.epochs)
    if config.epochs < max(done, planned):
        raise ValueError(
            f"{path}: --resume --epochs {config.epochs}, but the checkpoint has {done} of {planned} epochs; "
            f"--epochs may grow, not shrink (resume with --epochs {max(done, planned)} or more)"
        )
    if changed:
        what = ", ".join(f"{k} {old!r} -> {new!r}" for k, (old, new) in changed.items())
        raise ValueError(
            f"{path}: --resume continues the run with its own settings, but {what} differ; "
            "resume with the original values, or train anew into another --out (e.g. with a lower --lr)"
        )


def check_finite_weights(model: nn.Module, epoch: int) -> None:
    """Raise NonFiniteLossError naming the first parameter with NaN/Inf (nothing is saved)."""
    for name, p in model.named_parameters():
        if not torch.isfinite(p).all():
            index = int(torch.nonzero(~torch.isfinite(p.detach().flatten()))[0])
            raise NonFiniteLossError(
                f"parameter {name} holds NaN/Inf (flat index {index}) after epoch {epoch}; the last "
                "checkpoint is kept; lower the learning rate (--lr) or check the inputs"
            )


def check_finite(dataset: ArrayDataset, what: str) -> None:
    bad = ~torch.isfinite(dataset.images).all(dim=1)
    if bad.any():
        idx = torch.nonzero(bad).flatten()
        raise ValueError(
            f"{what} set has {idx.numel()} example(s) with NaN/Inf values (first at index "
            f"{int(idx[0])}); clean or drop them before training"
        )


@torch.no_grad()
def evaluate(
    model: nn.Module, dataset: ArrayDataset, batch_size: int = 1000, world: World | None = None
) -> dict:
    """Mean cross-entropy and accuracy of ``model`` on ``dataset`` (each rank of ``world``
    evaluates a contiguous shard; the sums are all-reduced)."""
    world = world or World()
    model.eval()
    sums = torch.zeros(2, dtype=torch.float64)  # loss, correct
    mine = world.shard(torch.arange(len(dataset)))
    for start in range(0, mine.numel(), batch_size):
        idx = mine[start : start + batch_size]
        logits = model(dataset.images[idx])
        y = dataset.labels[idx]
        sums[0] += float(F.cross_entropy(logits, y, reduction="sum"))
        sums[1] += int((logits.argmax(dim=1) == y).sum())
    world.all_reduce(sums)
    n = max(len(dataset), 1)
    return {"loss": float(sums[0]) / n, "accuracy": int(sums[1]) / n}


def model_summary(model: nn.Module) -> dict:
    """nnz, density and per-layer fan statistics of the fully connected layers (a model
    with ``layer_live_weights()``, such as a peer library's net, counts its own)."""
    layers = []
    live = model.layer_live_weights() if hasattr(model, "layer_live_weights") else None
    for l, layer in enumerate(model.layers):
        if live is not None:
            nnz = live[l]
            stats = {
                "in_features": layer.in_features,
                "out_features": layer.out_features,
                "nnz": nnz,
                "density": nnz / (layer.in_features * layer.out_features),
                "kernel": type(layer).__module__.partition(".")[0],
            }
        elif isinstance(layer, SparseLinear):
            stats = fan_statistics(layer.edge_set())
            stats["kernel"] = layer.kernel
            if getattr(layer, "block", None):
                stats["block"] = layer.block
                stats["block_edges"] = layer.num_block_edges
        else:
            stats = {
                "in_features": layer.in_features,
                "out_features": layer.out_features,
                "nnz": layer.weight.numel(),
                "density": 1.0,
                "kernel": "dense",
            }
        layers.append(stats)
    return {
        "nnz": model.nnz,
        "dense_nnz": model.dense_nnz,
        "density": model.nnz / model.dense_nnz,
        "layers": layers,
    }


def _train_epoch(model, optimizer, scheduler, dataset, config, epoch, progress, world: World, step=None):
    """One pass; returns (mean training loss, examples this rank processed)."""
    model.train()
    order = torch.randperm(
        len(dataset),
        generator=torch.Generator().manual_seed(derive_seed(config.seed, SALT_EPOCH_SHUFFLE, epoch)),
    )
    batches = range(0, len(dataset), config.batch_size)
    total, seen = 0.0, 0
    show = progress and world.is_main
    for b, start in enumerate(tqdm(batches, desc=f"epoch {epoch + 1}", leave=False, disable=not show)):
        batch = order[start : start + config.batch_size]
        idx = world.shard(batch)
        if world.active:  # DDP averages over ranks: this makes it the mean over the global batch
            shard_sum = F.cross_entropy(model(dataset.images[idx]), dataset.labels[idx], reduction="sum")
            loss = shard_sum * (world.size / batch.numel())
        else:
            loss = F.cross_entropy(model(dataset.images[idx]), dataset.labels[idx])
            shard_sum = loss * idx.numel()
        if not torch.isfinite(loss):
            raise NonFiniteLossError(
                f"loss became {float(loss.detach())} at epoch {epoch + 1}, batch {b}; "
                "lower the learning rate (--lr) or check the inputs"
            )
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        (step or optimizer.step)()
        scheduler.step()
        total += float(shard_sum.detach())
        seen += idx.numel()
    sums = world.all_reduce(torch.tensor([total, seen], dtype=torch.float64))
    return float(sums[0]) / max(float(sums[1]), 1.0), seen


def train(
    model: nn.Module,
    train_set: ArrayDataset,
    test_set: ArrayDataset,
    config: TrainConfig,
    out_dir=None,
    resume: bool = False,
    model_config: dict | None = None,
    dataset: str | None = None,
    overwrite: bool = False,
    world: World | None = None,
    sparse_step=None,
) -> dict:
    """Train ``model``; with ``out_dir`` write checkpoint.pt and metrics.json after every epoch.

    ``resume=True`` continues from ``out_dir/checkpoint.pt`` (which must belong to the
    same model config and training settings); a directory that already holds a
    checkpoint is refused unless ``resume`` or ``overwrite``, and is locked while the
    run writes into it. Returns the metrics dict (also written as metrics.json).
    ``world`` (default: the initialised process group, if any) trains data-parallel.
    ``sparse_step(optimizer, total_steps)``, if given, returns the callable that takes
    the place of ``optimizer.step()`` (a dynamic-sparsity algorithm that rewires the
    net between steps, such as the peers of ``mcnn.bench.peers``).
    """
    world = world or current_world()
    args = (model, train_set, test_set, config, out_dir, resume, model_config, dataset, world, sparse_step)
    if out_dir is None:
        return _train(*args)
    check_output_dir(out_dir, "checkpoint.pt", resume=resume, overwrite=overwrite)
    if not world.is_main:  # rank 0 holds the lock and writes
        return _train(*args)
    with locked_output_dir(out_dir):
        return _train(*args)


def _data_parallel(model: nn.Module, world: World):
    """(the module that trains, the comm-bytes counter): DDP over gloo when distributed.

    Buffers (the path pattern) are not broadcast at every step: they never change, and
    they are checked equal on every rank once, before DDP copies rank 0's weights."""
    counter = {"bytes": 0, "steps": 0}
    if not world.active:
        return model, counter
    from torch.distributed.algorithms.ddp_comm_hooks import default_hooks
    from torch.nn.parallel import DistributedDataParallel

    check_same(world, list(model.state_dict().values()), "the model (its path pattern and initial weights)")
    ddp = DistributedDataParallel(model, forward_sync_buffers=False)

    def counting_allreduce(state, bucket):
        counter["bytes"] += bucket.buffer().numel() * bucket.buffer().element_size()
        if bucket.is_last():
            counter["steps"] += 1
        return default_hooks.allreduce_hook(None, bucket)

    ddp.register_comm_hook(None, counting_allreduce)
    return ddp, counter


def _train(
    model, train_set, test_set, config, out_dir, resume, model_config, dataset, world, sparse_step
) -> dict:
    check_finite(train_set, "training")
    check_finite(test_set, "test")
    optimizer = make_optimizer(model, config)
    steps_per_epoch = math.ceil(len(train_set) / config.batch_size)
    scheduler = make_scheduler(optimizer, config, steps_per_epoch)
    step = sparse_step(optimizer, config.epochs * steps_per_epoch) if sparse_step is not None else None
    out_dir = Path(out_dir) if out_dir is not None else None
    ckpt_path = out_dir / "checkpoint.pt" if out_dir else None
    history, start_epoch = [], 0
    if resume:
        if ckpt_path is None or not ckpt_path.is_file():
            raise FileNotFoundError(f"--resume: no checkpoint at {ckpt_path}; train without --resume first")
        checkpoint = read_checkpoint(ckpt_path)
        if model_config is not None and checkpoint["model_config"] != model_config:
            raise ValueError(
                f"{ckpt_path} was trained with model config {checkpoint['model_config']}, "
                f"not {model_config}; resume with the same options or use a new --out"
            )
        _check_resumable(ckpt_path, checkpoint, config)
        model.load_state_dict(checkpoint["model_state"])
        optimizer.load_state_dict(checkpoint["optimizer_state"])
        scheduler.load_state_dict(checkpoint["scheduler_state"])
        history, start_epoch = checkpoint["history"], checkpoint["epoch"]
    summary = model_summary(model)
    net, comm = _data_parallel(model, world)
    metrics = {}
    for epoch in range(start_epoch, config.epochs):
        t0 = time.perf_counter()
        train_loss, examples = _train_epoch(
            net, optimizer, scheduler, train_set, config, epoch, config.progress, world, step
        )
        seconds = time.perf_counter() - t0
        rates = world.all_gather_floats(examples / seconds)
        result = evaluate(model, test_set, config.eval_batch_size, world)
        history.append(
            {
                "epoch": epoch + 1,
                "train_loss": train_loss,
                "test_loss": result["loss"],
                "test_accuracy": result["accuracy"],
                "seconds": seconds,
                "world_size": world.size,
                "rank_examples_per_second": rates,
                "allreduce_bytes_per_step": comm["bytes"] / max(comm["steps"], 1),
            }
        )
        metrics = _metrics(history, summary, config, model_config, dataset, getattr(train_set, "files", None))
        check_finite_weights(model, epoch + 1)
        if out_dir is not None and world.is_main:
            save_checkpoint(
                ckpt_path,
                model,
                model_config,
                dataset=dataset,
                epoch=epoch + 1,
                history=history,
                optimizer_state=optimizer.state_dict(),
                scheduler_state=scheduler.state_dict(),
                train_config=dataclasses.asdict(config),
            )
            atomic_write_json(metrics, out_dir / "metrics.json")
    if not metrics:
        result = evaluate(model, test_set, config.eval_batch_size, world)
        files = getattr(train_set, "files", None)
        metrics = _metrics(history, summary, config, model_config, dataset, files, result)
    return metrics


def _metrics(history, summary, config, model_config, dataset, data_files=None, final=None) -> dict:
    model_config = model_config or {}
    last = history[-1] if history else {}
    return {
        "test_accuracy": final["accuracy"] if final else last.get("test_accuracy"),
        "test_loss": final["loss"] if final else last.get("test_loss"),
        "nnz": summary["nnz"],
        "dense_nnz": summary["dense_nnz"],
        "density": summary["density"],
        "train_seconds": sum(h["seconds"] for h in history),
        "epochs": len(history),
        "walk": model_config.get("walk"),
        "paths_per_input": model_config.get("paths_per_input"),
        "seed": model_config.get("seed"),
        "sizes": list(model_config.get("sizes", [])),
        "dataset": dataset,
        "data_files": dict(data_files or {}),  # {path: SHA-256} of what was read
        "train_config": dataclasses.asdict(config),
        "world_size": last.get("world_size", 1),
        "rank_examples_per_second": last.get("rank_examples_per_second"),
        "allreduce_bytes_per_step": last.get("allreduce_bytes_per_step", 0),
        "layers": summary["layers"],
        "history": history,
    }
