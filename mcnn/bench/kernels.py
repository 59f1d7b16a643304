"""PathLinear kernel crossover: one training step with the CSR kernel against the
dense-masked kernel over densities; sets the crossover densities in mcnn.layers."""

from __future__ import annotations

from pathlib import Path

import torch
from tqdm.auto import tqdm

from ..files import atomic_save_figure, atomic_write_csv, atomic_write_json
from ..layers import PathLinear
from ..topology import EdgeSet
from .common import machine_info, pyplot, timing


def kernel_crossover(
    shapes=((784, 300), (4096, 4096)),
    densities=(0.01, 0.03, 0.1, 0.2, 0.3, 0.5),
    batch: int = 128,
    repeats: int = 15,
    out_dir="benchmarks",
    progress: bool = True,
    command: str = "",
) -> dict:
    """Time one training step of PathLinear per kernel; write kernels.{json,csv,png}."""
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
        rows.append(row)
    crossover = {}
    for n_in, n_out in shapes:
        mine = [r for r in rows if (r["in_features"], r["out_features"]) == (n_in, n_out)]
        slower = [r["density"] for r in mine if r["csr_ms"] > r["dense_ms"]]
        crossover[f"{n_in}x{n_out}"] = min(slower) if slower else None
    result = {
        "benchmark": "kernels",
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
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("density (% of dense weights)")
    ax.set_ylabel(f"training step, batch {batch} (ms, median)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title("PathLinear kernels: forward + backward")
    atomic_save_figure(fig, path)
    plt.close(fig)
