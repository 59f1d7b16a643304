"""Training the denoiser (Lehtinen et al., "Noise2Noise: learning image restoration
without clean data", ICML 2018): input one noisy render, target an independent noisy render of the
same view, loss the relative L2 (f - y)^2 / (f_detached + 0.01)^2 in linear HDR,
whose minimiser over the target's noise is E[y], the clean image, because the
denominator is held fixed. ``target="clean"`` trains the same model on high-spp
targets, the baseline Noise2Noise is measured against.

Checkpoints (model config, state, training config, step, losses, seconds) are
written atomically every ``checkpoint_every`` steps.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from mcnn.files import atomic_save

from .model import Denoiser, features, sanitize


@dataclass
class DenoiserConfig:
    target: str = "noisy"  # "noisy" (Noise2Noise) or "clean"
    steps: int = 6000
    batch: int = 16
    crop: int = 48  # random crops of this size (a multiple of the stride)
    lr: float = 2e-3
    widths: tuple = (32, 48, 64, 80)
    density: float = 0.5
    kernel: int = 5  # predicted filter size (0: direct prediction)
    demodulate: bool = True
    seed: int = 0
    checkpoint_every: int = 250

    def __post_init__(self):
        if self.target not in ("noisy", "clean"):
            raise ValueError(f"target={self.target!r}: expected 'noisy' (Noise2Noise) or 'clean'")
        for name in ("steps", "batch", "crop"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}={getattr(self, name)}: must be >= 1")
        if not self.lr > 0:
            raise ValueError(f"lr={self.lr}: must be > 0")


def relative_l2(pred: torch.Tensor, target: torch.Tensor, eps: float = 0.01) -> torch.Tensor:
    """mean (f - y)^2 / (f_detached + eps)^2 (Lehtinen et al. 2018): minimised by f = E[y]."""
    return ((pred - target) ** 2 / (pred.detach() + eps) ** 2).mean()


def _stack(views, keys, idx) -> torch.Tensor:
    """(B, 3, H, W) of views[idx[b]][keys[b]]."""
    return torch.stack([torch.from_numpy(views[i][k]).permute(2, 0, 1) for i, k in zip(idx, keys)])


def training_batch(views, config: DenoiserConfig, rng: np.random.Generator):
    """(features, target) of a random batch: views, input spp, which of the pair is the
    input, and crop positions are drawn from ``rng``."""
    idx = rng.integers(len(views), size=config.batch)
    levels = sorted(int(k.split("_")[-1]) for k in views[0] if k.startswith("noisy_a_"))
    spps = rng.choice(levels, size=config.batch)
    swap = rng.random(config.batch) < 0.5
    inp = _stack(views, [f"noisy_{'b' if s else 'a'}_{p}" for p, s in zip(spps, swap)], idx)
    if config.target == "noisy":  # the other render of the same view and spp
        tgt = _stack(views, [f"noisy_{'a' if s else 'b'}_{p}" for p, s in zip(spps, swap)], idx)
    else:
        tgt = _stack(views, ["clean"] * config.batch, idx)
    albedo = _stack(views, ["albedo"] * config.batch, idx)
    normal = _stack(views, ["normal"] * config.batch, idx)
    h, w = inp.shape[-2:]
    c = min(config.crop, h, w)
    ys, xs = rng.integers(h - c + 1, size=config.batch), rng.integers(w - c + 1, size=config.batch)

    def crop(t):
        return torch.stack([t[i, :, y : y + c, x : x + c] for i, (y, x) in enumerate(zip(ys, xs))])

    target = sanitize(crop(tgt), "color")
    return features(crop(inp), crop(albedo), crop(normal)), target


def train_denoiser(
    views: list[dict],
    config: DenoiserConfig,
    out_dir=None,
    progress: bool = True,
    model: Denoiser | None = None,
) -> tuple[Denoiser, dict]:
    """Train on cached views (rendering.denoise.data); checkpoints go to out_dir atomically."""
    if not views:
        raise ValueError("no training views: generate some with rendering.denoise.data.load_views")
    if config.target == "clean" and not all("clean" in v for v in views):
        raise ValueError("target='clean' needs views with clean targets (DataSpec.clean_spp > 0)")
    torch.manual_seed(config.seed)
    model = model or Denoiser(config.widths, config.density, config.seed, config.kernel, config.demodulate)
    if config.crop % model.stride:
        raise ValueError(f"crop={config.crop}: must be a multiple of the model's stride {model.stride}")
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=config.lr, total_steps=config.steps, pct_start=0.1
    )
    rng = np.random.default_rng(config.seed)
    out_dir = Path(out_dir) if out_dir else None
    losses, t0 = [], time.perf_counter()
    model.train()
    with tqdm(
        range(config.steps), desc=f"train-denoiser ({config.target} targets)", disable=not progress
    ) as bar:
        for step in bar:
            feat, target = training_batch(views, config, rng)
            loss = relative_l2(model.radiance(feat), target)
            if not torch.isfinite(loss):
                raise RuntimeError(f"step {step}: the loss is {float(loss)}; lower --lr")
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            losses.append(float(loss.detach()))
            bar.set_postfix(loss=f"{np.mean(losses[-50:]):.4f}")
            if out_dir and ((step + 1) % config.checkpoint_every == 0 or step + 1 == config.steps):
                save_checkpoint(
                    model, config, step + 1, losses, out_dir / "checkpoint.pt", time.perf_counter() - t0
                )
    history = {"losses": losses, "seconds": time.perf_counter() - t0, "steps": config.steps}
    return model, history


def save_checkpoint(
    model: Denoiser, config: DenoiserConfig, step: int, losses, path: Path, seconds: float
) -> None:
    atomic_save(
        {
            "kind": "mcnn-denoiser",
            "model": model.config(),
            "state": model.state_dict(),
            "train": asdict(config),
            "step": step,
            "losses": list(losses),
            "seconds": seconds,
        },
        path,
    )


def finished_checkpoint(path, config: DenoiserConfig) -> dict | None:
    """The history of a finished training run with exactly this configuration, else None."""
    path = Path(path)
    if not path.is_file():
        return None
    ck = torch.load(path, map_location="cpu", weights_only=True)
    train = {**asdict(config), "widths": list(config.widths)}
    saved = {**ck.get("train", {}), "widths": list(ck.get("train", {}).get("widths", []))}
    if saved != train or ck.get("step") != config.steps or "seconds" not in ck:
        return None
    return {"losses": ck["losses"], "seconds": ck["seconds"], "steps": ck["step"]}


def load_checkpoint(path) -> Denoiser:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such denoiser checkpoint")
    ck = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(ck, dict) or ck.get("kind") != "mcnn-denoiser":
        raise ValueError(
            f"{path}: not an mcnn denoiser checkpoint (train one with `mcnn-render train-denoiser`)"
        )
    model = Denoiser(**ck["model"])
    model.load_state_dict(ck["state"])
    return model
