"""Kernel crossovers of the path layers over densities, on random patterns.

* training (one forward + backward, batch 128): PathLinear's CSR kernel against its
  dense-masked kernel (sets ``auto_kernel``'s crossover densities in mcnn.layers), and
  a BlockPathLinear (B = 16) holding about the same nnz in random blocks;
* inference (forward without gradients, batch 1, 64, 256): CSR against the cached
  dense weight, and the kernel ``inference_kernel``'s rule picks, with its regret
  (time of the pick over the faster of the two).
"""

from __future__ import annotations

from pathlib import Path

import torch
from tqdm.auto import tqdm

from ..blocks import BlockPathLinear, num_blocks
from ..files import atomic_save_figure, atomic_write_csv, atomic_write_json
from ..layers import PathLinear, inference_kernel
from ..topology import EdgeSet
from .common import machine_info, pyplot, timing


def kernel_crossover(
    shapes=((784, 300), (300, 300), (4096, 4096)),
    densities=(0.01, 0.03, 0.1, 0.2, 0.3, 0.5),
    batch: int = 128,
    inference_batches=(1, 64, 256),
    block: int = 16,
    repeats: int = 15,
    out_dir="runs/bench-kernels",
    progress: bool = True,
    command: str = "",
) -> dict:
    """Time one training step of PathLinear per kernel; write kernels.{json,csv,png}."""
    if not densities or any(not 0 < d <= 1 for d in densities):
        raise ValueError(f"densities={list(densities)}: expected shares of the weights in (0, 1]")
    if batch < 1 or not inference_batches or min(inference_batches) < 1:
        raise ValueError(f"batch={batch}, inference_batches={list(inference_batches)}: need batch sizes >= 1")
    rows = []
    jobs = [(shape, d) for shape in shapes for d in densities]
    for (n_in, n_out), density in tqdm(jobs, desc="bench kernels", disable=not progress):
        g = torch.Generator().manual_seed(0)
        nnz = max(1, int(density * n_in * n_out))
        flat = torch.randperm(n_in * n_out, generator=g)[:nnz]
        edges = EdgeSet.from_pairs(flat // n_in, flat % n_in, n_in, n_out)
        x = torch.randn(batch, n_in, generator=g)
        row = {"in_features": n_in, "out_features": n_out, "density": density, "batch": batch}
        for kernel in ("csr", "dense"):
            layer = PathLinear(n_in, n_out, edges, kernel=kernel, generator=g)

            def step():
                layer.zero_grad(set_to_none=True)
                layer(x).square().mean().backward()

            row[f"{kernel}_ms"] = timing(step, repeats, warmup=3).median_ms
        row["dense_over_csr"] = row["dense_ms"] / row["csr_ms"]
        blocks = _random_block_layer(n_in, n_out, block, nnz, g)
        row["block_nnz"] = blocks.nnz

        def block_step():
            blocks.zero_grad(set_to_none=True)
            blocks(x).square().mean().backward()

        row[f"block{block}_ms"] = timing(block_step, repeats, warmup=3).median_ms
        row[f"csr_over_block{block}_per_nnz"] = (row["csr_ms"] / nnz) / (row[f"block{block}_ms"] / blocks.nnz)
        layers = {k: PathLinear(n_in, n_out, edges, kernel=k, generator=g).eval() for k in ("csr", "dense")}
        for b in inference_batches:
            xb = torch.randn(b, n_in, generator=g)
            with torch.no_grad():
                for kernel, layer in layers.items():
                    row[f"{kernel}_infer_ms_batch{b}"] = timing(
                        lambda: layer(xb), 3 * repeats, warmup=3
                    ).median_ms
            pick = inference_kernel(n_in, n_out, edges.nnz / (n_in * n_out), b)
            best = min(row[f"csr_infer_ms_batch{b}"], row[f"dense_infer_ms_batch{b}"])
            row[f"rule_pick_batch{b}"] = pick
            row[f"rule_regret_batch{b}"] = row[f"{pick}_infer_ms_batch{b}"] / best
        rows.append(row)
    crossover = {}
    for n_in, n_out in shapes:
        mine = [r for r in rows if (r["in_features"], r["out_features"]) == (n_in, n_out)]
        slower = [r["density"] for r in mine if r["csr_ms"] > r["dense_ms"]]
        crossover[f"{n_in}x{n_out}"] = min(slower) if slower else None
    regrets = [r[f"rule_regret_batch{b}"] for r in rows for b in inference_batches]
    result = {
        "benchmark": "kernels",
        "inference_rule_regret": {"max": max(regrets), "median": sorted(regrets)[len(regrets) // 2]},
        "command": command,
        "machine": machine_info(),
        "crossover_density": crossover,
        "rows": rows,
    }
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(result, out_dir / "kernels.json")
    atomic_write_csv(rows, out_dir / "kernels.csv")
    _plot_kernels(rows, shapes, batch, out_dir / "kernels.png")
    return result


def _random_block_layer(n_in: int, n_out: int, block: int, nnz: int, g) -> BlockPathLinear:
    """A BlockPathLinear over random distinct blocks holding about ``nnz`` weights."""
    nb_in, nb_out = num_blocks(n_in, block), num_blocks(n_out, block)
    count = min(max(1, round(nnz / block**2)), nb_in * nb_out)
    flat = torch.randperm(nb_in * nb_out, generator=g)[:count]
    edges = EdgeSet.from_pairs(flat // nb_in, flat % nb_in, nb_in, nb_out)
    return BlockPathLinear(n_in, n_out, block, edges, generator=g)


def _plot_kernels(rows, shapes, batch, path: Path) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    for n_in, n_out in shapes:
        mine = [r for r in rows if (r["in_features"], r["out_features"]) == (n_in, n_out)]
        d = [100 * r["density"] for r in mine]
        (line,) = ax.plot(d, [r["csr_ms"] for r in mine], "o-", label=f"csr {n_in}x{n_out}")
        ax.plot(
            d,
            [r["dense_ms"] for r in mine],
            "s--",
            color=line.get_color(),
            label=f"dense-masked {n_in}x{n_out}",
        )
        block_key = next(k for k in mine[0] if k.startswith("block") and k.endswith("_ms"))
        ax.plot(
            d,
            [r[block_key] for r in mine],
            "^:",
            color=line.get_color(),
            label=f"{block_key[:-3]} {n_in}x{n_out}",
        )
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("density (% of dense weights)")
    ax.set_ylabel(f"training step, batch {batch} (ms, median)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title("PathLinear kernels: forward + backward")
    atomic_save_figure(fig, path)
    plt.close(fig)
