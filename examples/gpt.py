"""Path nets on a model people train today: a small character-level GPT.

nanoGPT's structure written out (Karpathy, github.com/karpathy/nanoGPT, model.py):
token and position embeddings, pre-norm blocks of causal self-attention and a GELU
MLP, a final layer norm and a linear head, trained with AdamW (warm-up, cosine decay,
gradient clipping) on a corpus every machine has without a download: a fixed list of
the Python standard library's own source files (``sysconfig.get_paths()["stdlib"]``),
read as bytes (vocabulary 256), the first 90 % for training and the last 10 % for
validation; the files found, their byte count and SHA-256 are recorded.

Rows, all at the same steps, batch and schedule (the attention and MLP projections of
every block are what gets sparse; embeddings, norms and the head stay dense):

* ``dense``: the GPT as written;
* ``paths``: ``mcnn.sparsify(gpt, walk="sobol", num_paths=P)`` on the projections, P
  picked so they keep ``--density`` of their weights;
* ``padded-paths``: the same with ``walk="padded"`` (the Sobol' walk's neurons per layer,
  consecutive layers paired at random; ``mcnn.paths``);
* ``block-paths``: the same with ``block=16`` (dense 16 x 16 blocks on a walk over blocks);
* ``sparselab-static`` / ``-set`` / ``-rigl`` (if SparseLab is installed,
  ``pip install -e '.[peers]'``): ``sparselab.SparseLinear`` at the path net's
  per-layer nnz, with its Static / SET / RigL algorithms;
* ``compressed``: ``mcnn.compress`` of the trained dense GPT's projections to
  ``--density`` of their weights (integer levels, one scale per neuron, calibrated
  on a training batch), evaluated without fine-tuning.

Each row trains in a fresh process, so its peak resident memory is its own (the peak
is reset once the corpus is read, ``mcnn.bench.common.reset_peak_rss``). Written to
``--out``: ``gpt.json`` (settings, corpus, every curve), ``gpt.csv``
(one line per row) and ``gpt.png`` (validation loss in nats per character against
steps and against wall time).

Takes about 30 minutes on 2 cores at the defaults (4 layers, d_model 256, 4 heads,
context 128, batch 16, 600 steps, 7 rows); ``--small`` (2 layers, d_model 64, context
32, 40 steps, dense / paths / block-paths / compressed and SparseLab Static if
installed) about 25 seconds.

    python examples/gpt.py [--small] [--steps N] [--density 0.2] [--out benchmarks]
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import math
import multiprocessing
import os
import statistics
import sys
import sysconfig
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

import mcnn
from mcnn.bench.common import peak_rss, reset_peak_rss
from mcnn.layers import layer_nnz

STDLIB_FILES = (
    "argparse.py", "ast.py", "calendar.py", "collections/__init__.py", "configparser.py", "csv.py",
    "dataclasses.py", "difflib.py", "email/message.py", "enum.py", "fractions.py", "functools.py",
    "gettext.py", "heapq.py", "inspect.py", "json/decoder.py", "json/encoder.py", "logging/__init__.py",
    "pickle.py", "pprint.py", "random.py", "shutil.py", "statistics.py", "string.py", "subprocess.py",
    "tarfile.py", "textwrap.py", "threading.py", "tokenize.py", "typing.py", "unittest/case.py",
    "urllib/parse.py", "_pydecimal.py",
)  # fmt: skip
VALIDATION_SHARE = 0.1
BLOCK = 16


@dataclass
class Settings:
    layers: int = 4
    d_model: int = 256
    heads: int = 4
    context: int = 128
    batch: int = 16
    steps: int = 600
    lr: float = 1e-3
    warmup: int = 50
    eval_every: int = 50
    eval_windows: int = 64
    density: float = 0.2
    seed: int = 0
    threads: int = 0  # 0: torch's default


# -- the corpus ------------------------------------------------------------------------


def stdlib_corpus() -> tuple[torch.Tensor, dict]:
    """The bytes of the STDLIB_FILES present in this Python (uint8 tensor) and a record
    of which files, how many bytes and their SHA-256."""
    root = Path(sysconfig.get_paths()["stdlib"])
    found = [name for name in STDLIB_FILES if (root / name).is_file()]
    if len(found) < len(STDLIB_FILES) // 2:
        raise FileNotFoundError(
            f"only {len(found)} of the {len(STDLIB_FILES)} corpus files are in {root}; "
            "this example needs the Python standard library's source files"
        )
    data = b"".join((root / name).read_bytes() for name in found)
    record = {
        "stdlib": str(root),
        "python": sys.version.split()[0],
        "files": found,
        "missing": [n for n in STDLIB_FILES if n not in found],
        "bytes": len(data),
        "sha256": hashlib.sha256(data).hexdigest(),
        "validation_share": VALIDATION_SHARE,
    }
    return torch.frombuffer(bytearray(data), dtype=torch.uint8).long(), record


def splits(s: Settings) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(training bytes, validation bytes, the fixed starts of the validation windows)."""
    data, _ = stdlib_corpus()
    split = int(len(data) * (1 - VALIDATION_SHARE))
    train_data, val_data = data[:split], data[split:]
    g = torch.Generator().manual_seed(s.seed)
    val_starts = torch.randint(0, len(val_data) - s.context - 1, (s.eval_windows,), generator=g)
    return train_data, val_data, val_starts


def windows(data: torch.Tensor, starts: torch.Tensor, context: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(inputs, next-character targets) of the windows starting at ``starts``."""
    index = starts[:, None] + torch.arange(context + 1)
    chunk = data[index]
    return chunk[:, :-1], chunk[:, 1:]


# -- the model (nanoGPT's, without dropout) ---------------------------------------------


class CausalSelfAttention(nn.Module):
    def __init__(self, d_model: int, heads: int):
        super().__init__()
        self.heads = heads
        self.c_attn = nn.Linear(d_model, 3 * d_model)  # q, k, v
        self.c_proj = nn.Linear(d_model, d_model)

    def forward(self, x):
        b, t, d = x.shape
        q, k, v = self.c_attn(x).split(d, dim=2)
        q, k, v = (z.view(b, t, self.heads, d // self.heads).transpose(1, 2) for z in (q, k, v))
        y = F.scaled_dot_product_attention(q, k, v, is_causal=True)
        return self.c_proj(y.transpose(1, 2).reshape(b, t, d))


class MLP(nn.Module):
    def __init__(self, d_model: int):
        super().__init__()
        self.c_fc = nn.Linear(d_model, 4 * d_model)
        self.c_proj = nn.Linear(4 * d_model, d_model)

    def forward(self, x):
        return self.c_proj(F.gelu(self.c_fc(x)))


class Block(nn.Module):
    def __init__(self, d_model: int, heads: int):
        super().__init__()
        self.ln_1, self.attn = nn.LayerNorm(d_model), CausalSelfAttention(d_model, heads)
        self.ln_2, self.mlp = nn.LayerNorm(d_model), MLP(d_model)

    def forward(self, x):
        x = x + self.attn(self.ln_1(x))
        return x + self.mlp(self.ln_2(x))


class GPT(nn.Module):
    def __init__(self, s: Settings, vocab: int = 256):
        super().__init__()
        self.wte, self.wpe = nn.Embedding(vocab, s.d_model), nn.Embedding(s.context, s.d_model)
        self.blocks = nn.ModuleList(Block(s.d_model, s.heads) for _ in range(s.layers))
        self.ln_f, self.lm_head = nn.LayerNorm(s.d_model), nn.Linear(s.d_model, vocab, bias=False)
        for name, p in self.named_parameters():  # nanoGPT's init: N(0, 0.02), residual projections scaled
            if p.dim() == 2:
                std = 0.02 / math.sqrt(2 * s.layers) if name.endswith("c_proj.weight") else 0.02
                nn.init.normal_(p, 0.0, std)
            elif name.endswith("bias"):
                nn.init.zeros_(p)

    def forward(self, idx):
        x = self.wte(idx) + self.wpe(torch.arange(idx.shape[1]))
        for block in self.blocks:
            x = block(x)
        return self.lm_head(self.ln_f(x))


def projections(model: nn.Module) -> list[str]:
    """The attention and MLP projections of every block, the layers made sparse."""
    return [n for n, m in model.named_modules() if n.startswith("blocks.") and isinstance(m, nn.Linear)]


def projection_nnz(model: nn.Module, names) -> dict[str, int]:
    """Weights per projection (mcnn's and SparseLab's layers count their live ones)."""
    layers = {n: model.get_submodule(n) for n in names}
    return {n: int(m.nnz) if hasattr(m, "nnz") else layer_nnz(m) for n, m in layers.items()}


def projection_density(model: nn.Module, names) -> float:
    dense = sum(model.get_submodule(n).in_features * model.get_submodule(n).out_features for n in names)
    return sum(projection_nnz(model, names).values()) / dense


def sparsify_to(
    gpt: GPT, density: float, block: int | None, seed: int, walk: str = "sobol"
) -> tuple[nn.Module, int]:
    """``mcnn.sparsify`` of the projections with the fewest paths P (per chain) that keep
    at least ``density`` of their weights (bisection: the kept share grows with P)."""
    names = projections(gpt)
    widest = max(max(m.in_features, m.out_features) for m in map(gpt.get_submodule, names))
    low = high = widest if block is None else math.ceil(widest / block)  # every neuron (block) covered

    def kept(paths: int) -> float:
        return projection_density(
            mcnn.sparsify(gpt, walk, num_paths=paths, block=block, seed=seed, layers=names), names
        )

    while kept(high) < density:
        low, high = high, 2 * high
    while low < high:
        mid = (low + high) // 2
        low, high = (mid + 1, high) if kept(mid) < density else (low, mid)
    return mcnn.sparsify(gpt, walk, num_paths=high, block=block, seed=seed, layers=names), high


# -- one row, in its own process ----------------------------------------------------------


def lr_at(step: int, s: Settings) -> float:
    """Linear warm-up, then cosine decay to lr / 10 (nanoGPT's get_lr)."""
    if step < s.warmup:
        return s.lr * (step + 1) / s.warmup
    t = (step - s.warmup) / max(s.steps - s.warmup, 1)
    return s.lr / 10 + 0.5 * (1 + math.cos(math.pi * min(t, 1.0))) * (s.lr - s.lr / 10)


@torch.no_grad()
def validation_loss(model: nn.Module, data: torch.Tensor, starts: torch.Tensor, s: Settings) -> float:
    """Mean cross-entropy (nats per character) over the fixed validation windows."""
    model.eval()
    total = 0.0
    for chunk in starts.split(16):
        x, y = windows(data, chunk, s.context)
        total += float(F.cross_entropy(model(x).flatten(0, 1), y.flatten(), reduction="sum"))
    model.train()
    return total / (starts.numel() * s.context)


def build_row(row: str, s: Settings):
    """(model, the step after optimizer.step() or None, row facts)."""
    torch.manual_seed(s.seed)
    gpt = GPT(s)
    names = projections(gpt)
    facts = {}
    after_step = None
    if row == "dense":
        model = gpt
    elif row in ("paths", "padded-paths", "block-paths"):
        block, walk = (
            (BLOCK if row == "block-paths" else None),
            ("padded" if row == "padded-paths" else "sobol"),
        )
        model, paths = sparsify_to(gpt, s.density, block, s.seed, walk)
        facts["num_paths_per_chain"] = paths
    elif row.startswith("sparselab-"):
        from mcnn.bench.peers import sparselab_sparsify

        reference, _ = sparsify_to(gpt, s.density, None, s.seed)  # the paths row's per-layer nnz
        algorithm = {"static": "Static", "set": "SET", "rigl": "RigL"}[row.split("-", 1)[1]]
        model, algo = sparselab_sparsify(gpt, projection_nnz(reference, names), algorithm, s.seed)
        after_step = algo.step
    else:
        raise ValueError(
            f"row {row!r}: expected dense, paths, padded-paths, block-paths or sparselab-static/set/rigl"
        )
    per_layer = projection_nnz(model, names)
    facts["layer_density"] = {  # per projection of the first block (every block has the same)
        n.split(".", 2)[2]: k / (gpt.get_submodule(n).in_features * gpt.get_submodule(n).out_features)
        for n, k in per_layer.items()
        if n.startswith("blocks.0.")
    }
    facts["projection_nnz"] = sum(per_layer.values())
    facts["projection_density"] = projection_density(model, names)
    facts["parameters"] = sum(p.numel() for p in model.parameters())
    return model, after_step, facts


def run_row(row: str, s: Settings, checkpoint: str | None) -> dict:
    """Train one row from scratch; its curve, step times and peak RSS (this process)."""
    if s.threads:
        torch.set_num_threads(s.threads)
    train_data, val_data, val_starts = splits(s)
    rss_before = reset_peak_rss()
    model, after_step, facts = build_row(row, s)
    optimizer = torch.optim.AdamW(model.parameters(), lr=s.lr, betas=(0.9, 0.99), weight_decay=0.1)
    batches = torch.Generator().manual_seed(s.seed + 1)  # the same batches for every row
    curve, step_seconds, wall = [], [], 0.0
    for step in range(s.steps + 1):
        if step % s.eval_every == 0 or step == s.steps:
            curve.append(
                {"step": step, "seconds": wall, "val_loss": validation_loss(model, val_data, val_starts, s)}
            )
        if step == s.steps:
            break
        starts = torch.randint(0, len(train_data) - s.context - 1, (s.batch,), generator=batches)
        x, y = windows(train_data, starts, s.context)
        for group in optimizer.param_groups:
            group["lr"] = lr_at(step, s)
        t0 = time.perf_counter()
        loss = F.cross_entropy(model(x).flatten(0, 1), y.flatten())
        if not torch.isfinite(loss):
            raise FloatingPointError(f"row {row}: loss {float(loss)} at step {step}; lower --lr")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimizer.step()
        if after_step is not None:
            after_step()
        step_seconds.append(time.perf_counter() - t0)
        wall += step_seconds[-1]
    if checkpoint:  # the dense row hands its weights to the compressed row
        tmp = Path(checkpoint).with_suffix(".tmp")
        torch.save(model.state_dict(), tmp)
        os.replace(tmp, checkpoint)
    median = statistics.median(step_seconds[len(step_seconds) // 10 :])  # warm-up steps left out
    return {
        "row": row,
        **facts,
        "val_loss": curve[-1]["val_loss"],
        "step_ms": 1000 * median,
        "tokens_per_second": s.batch * s.context / median,
        "train_seconds": wall,
        "peak_rss_bytes": peak_rss(),
        "rss_before_model_bytes": rss_before,
        "curve": curve,
    }


def compressed_row(s: Settings, checkpoint: str) -> dict:
    """``mcnn.compress`` of the trained dense GPT's projections, evaluated as is."""
    train_data, val_data, val_starts = splits(s)
    gpt = GPT(s)
    gpt.load_state_dict(torch.load(checkpoint, weights_only=True))
    names = projections(gpt)
    starts = torch.randint(
        0, len(train_data) - s.context - 1, (32,), generator=torch.Generator().manual_seed(s.seed + 2)
    )
    calibration, _ = windows(train_data, starts, s.context)
    t0 = time.perf_counter()
    small = mcnn.compress(gpt, fraction=s.density, layers=names, calibration=calibration, seed=s.seed)
    seconds = time.perf_counter() - t0
    return {
        "row": "compressed",
        "projection_nnz": sum(projection_nnz(small, names).values()),
        "projection_density": projection_density(small, names),
        "val_loss": validation_loss(small, val_data, val_starts, s),
        "dense_val_loss": validation_loss(gpt, val_data, val_starts, s),
        "compress_seconds": seconds,
    }


# -- the benchmark ------------------------------------------------------------------------


def plot(result: dict, path: Path) -> None:
    from mcnn.bench.common import pyplot
    from mcnn.files import atomic_save_figure

    plt = pyplot()
    fig, (by_step, by_time) = plt.subplots(1, 2, figsize=(11, 4.2))
    for r in result["rows"]:
        if "curve" not in r:
            continue
        label = f"{r['row']} ({100 * r['projection_density']:.0f} %, {r['val_loss']:.3f})"
        by_step.plot([c["step"] for c in r["curve"]], [c["val_loss"] for c in r["curve"]], label=label)
        by_time.plot([c["seconds"] for c in r["curve"]], [c["val_loss"] for c in r["curve"]], label=r["row"])
    curves = [r["curve"] for r in result["rows"] if len(r.get("curve", ())) > 1]
    top = max(c[1]["val_loss"] for c in curves) + 0.1 if curves else None  # the first eval after step 0
    for ax, xlabel in ((by_step, "training step"), (by_time, "training seconds (steps only)")):
        ax.set_ylim(top=top)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("validation loss (nats per character)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    s = result["settings"]
    fig.suptitle(
        f"char-level GPT on Python's stdlib source: {s['layers']} layers, d_model {s['d_model']}, "
        f"context {s['context']}, batch {s['batch']}"
    )
    atomic_save_figure(fig, path)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--small", action="store_true", help="2 layers, d_model 64, 40 steps (about 40 s)")
    parser.add_argument("--steps", type=int, default=None, help="training steps of every row (default 600)")
    parser.add_argument("--density", type=float, default=0.2, help="share of the projections' weights kept")
    parser.add_argument("--rows", default=None, help="comma-separated rows (default: all that can run)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads per row (default: torch's)")
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="folder for gpt.{json,csv,png} (default runs/gpt, with --small runs/gpt-small; the committed "
        "full run is benchmarks/: --out benchmarks --overwrite replaces it)",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace the gpt.json already in --out")
    args = parser.parse_args(argv)
    if args.out is None:
        args.out = Path("runs") / ("gpt-small" if args.small else "gpt")
    from mcnn.files import OutputDirError, check_output_dir

    try:
        check_output_dir(args.out, "gpt.json", overwrite=args.overwrite)
    except OutputDirError as err:
        parser.error(str(err))
    if not 0 < args.density < 1:
        parser.error(f"--density {args.density}: expected a share in (0, 1)")
    s = Settings(density=args.density, threads=args.threads)
    if args.small:
        s = Settings(layers=2, d_model=64, heads=2, context=32, batch=8, steps=40, warmup=5, eval_every=10,
                     eval_windows=16, density=args.density, threads=args.threads)  # fmt: skip
    if args.steps is not None:
        if args.steps < 1:
            parser.error(f"--steps {args.steps}: expected at least 1")
        s.steps = args.steps
    from mcnn.bench.peers import available_peers

    peer_rows, skipped = available_peers(["sparselab"])
    for line in skipped:
        print(line)
    rows = (
        ["dense", "paths", "block-paths"] if args.small else ["dense", "paths", "padded-paths", "block-paths"]
    )
    if peer_rows:
        rows += (
            ["sparselab-static"] if args.small else ["sparselab-static", "sparselab-set", "sparselab-rigl"]
        )
    if args.rows:
        rows = args.rows.split(",")
    _, corpus = stdlib_corpus()
    print(f"corpus: {len(corpus['files'])} stdlib files, {corpus['bytes']} bytes, sha256 {corpus['sha256']}")
    results = []
    context = multiprocessing.get_context("spawn")
    with tempfile.TemporaryDirectory() as tmp:
        checkpoint = str(Path(tmp) / "dense.pt")
        for row in rows:
            with context.Pool(1, maxtasksperchild=1) as pool:  # a fresh process: its own peak RSS
                r = pool.apply(run_row, (row, s, checkpoint if row == "dense" else None))
            results.append(r)
            print(
                f"{row:>17}: val loss {r['val_loss']:.3f} nats/char, "
                f"{100 * r['projection_density']:.1f} % of the projections, {r['step_ms']:.1f} ms/step, "
                f"{r['tokens_per_second']:.0f} tokens/s, peak RSS {r['peak_rss_bytes'] / 2**20:.0f} MB"
            )
        if "dense" in rows:
            r = compressed_row(s, checkpoint)
            results.append(r)
            print(
                f"{'compressed':>17}: val loss {r['val_loss']:.3f} nats/char "
                f"(dense {r['dense_val_loss']:.3f}), {100 * r['projection_density']:.1f} % of the projections"
            )
    dense = next((r for r in results if r["row"] == "dense"), None)
    for r in results:
        if dense is not None and r is not dense:
            r["val_loss_minus_dense"] = r["val_loss"] - dense["val_loss"]
            if "step_ms" in r:
                r["step_time_vs_dense"] = r["step_ms"] / dense["step_ms"]
    from mcnn.bench.common import machine_info
    from mcnn.files import atomic_open, atomic_write_json

    result = {
        "benchmark": "gpt",
        "command": " ".join(["python", "examples/gpt.py", *(argv if argv is not None else sys.argv[1:])]),
        "settings": asdict(s),
        "corpus": corpus,
        "machine": machine_info(),
        "peers_skipped": skipped,
        "rows": results,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(result, args.out / "gpt.json")
    keys = ["row", "projection_density", "projection_nnz", "val_loss", "val_loss_minus_dense", "step_ms",
            "step_time_vs_dense", "tokens_per_second", "peak_rss_bytes", "parameters"]  # fmt: skip
    with atomic_open(args.out / "gpt.csv", "w") as f:
        writer = csv.DictWriter(f, keys, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(results)
    plot(result, args.out / "gpt.png")
    print(f"wrote {args.out}/gpt.{{json,csv,png}}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
