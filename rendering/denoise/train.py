"""Training the denoiser (Lehtinen et al., "Noise2Noise: learning image restoration
without clean data", ICML 2018): input one noisy render, target an independent noisy
render of the same view, loss the relative L2 (f - y)^2 / (f_detached + 0.01)^2 in
linear HDR, whose minimiser over the target's noise is E[y], the clean image, because
the denominator is held fixed. Every view has two independent halves (a, b) of renders
at several spp; the default target (``noisy_target="pooled"``) is the other half's
renders pooled, sum_s s y_s / sum_s s (85 spp for 1, 4, 16 and 64): still noisy, still
independent of the input, so still unbiased, and with far fewer of the rare bright
pixels that make noisy HDR targets hard, at no extra rendering cost (``"pair"``: the
other half's render at the input's spp, as in the paper). ``target="clean"`` trains the
same model on high-spp targets, the baseline Noise2Noise is measured against.
Crops are flipped / transposed and their colour channels permuted (``augment``).

With ``variance`` the model also reads each input render's variance AOV (its tenth
feature, ``model.variance_feature``), so it can tell a 4-spp from a 64-spp pixel.
``spp_weighting="sqrt"`` weights each crop's loss by sqrt(s) / mean_levels sqrt(s) of its
input spp s: a crop's relative L2 falls about as 1 / s, so with equal weights the 1- and
4-spp crops rule the gradient and the model learns to blur as much at 64 spp (the
held-out gain from 16 to 64 spp was 0.3 dB); the weights shift the balance towards the
high-spp crops (each weight is fixed per level, independent of the crop's own target,
so the Noise2Noise minimiser is unchanged). ``emission``: inputs and targets with the
view's emission AOV subtracted, what the model sees at inference when it is given the
AOV (``split_emission``), so lights seen directly are neither filtered nor learned.
``pooled_inputs`` p: a share p of the crops takes as its input one half's renders pooled
(85 spp for 1, 4, 16 and 64; its variance sum_s (s / S)^2 var_s) and as its target the
other half pooled: a Noise2Noise pair above the highest rendered spp at no rendering
cost, so the model sees inputs nearer the 256 spp it is scored at. ``input_levels``: the
spp of the single-render inputs drawn (default every level; the weights' mean is over these):
views rendered with an extra high level (say 128) then give pooled inputs and targets of
sum_s s spp (213) without that level also being drawn as an input of its own.

Checkpoints (model config, state, training config, step, losses, seconds, and the
optimizer's, schedule's and batch generator's states) are written atomically every
``checkpoint_every`` steps; ``resume=True`` continues a stopped run from its last one,
step for step the run that was not stopped (tested bit for bit).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from mcnn.files import atomic_save, load_torch_file

from .model import Denoiser, features, sanitize


@dataclass
class DenoiserConfig:
    target: str = "noisy"  # "noisy" (Noise2Noise) or "clean"
    noisy_target: str = "pooled"  # "pooled": the other half's renders pooled; "pair": same spp
    steps: int = 2500
    batch: int = 8
    crop: int = 96  # random crops of this size (a multiple of the stride)
    lr: float = 2e-3
    widths: tuple = (32, 48, 64, 80, 96)
    density: float = 0.5
    kernel: int = 5  # predicted filter size (0: direct prediction)
    scales: int = 0  # U-Net levels that predict a kernel (multi-scale; 0: every level)
    guided: bool = True  # cross-bilateral terms (radiance, albedo, normal) in the kernels
    demodulate: bool = True
    augment: bool = True  # random flips / transposes and colour-channel permutations
    variance: bool = False  # the variance AOV as a fourth input
    noise_guide: bool = False  # with variance: a noise-normalised radiance distance in the kernels
    spp_weighting: str = "uniform"  # "uniform" or "sqrt": a crop's loss weight by its input spp
    emission: bool = False  # train on color - emission (the emission AOV kept out, as at inference)
    pooled_inputs: float = 0.0  # share of crops whose input is one half pooled (sum of the spp levels)
    # with variance and emission: the variance of the image less the emission seen directly (what
    # the model filters; ``RenderResult.reflected_variance``), not of the whole image
    reflected_variance: bool = False
    # the spp of the single-render inputs drawn (empty: every level of the views); pooled
    # inputs and targets still pool every level, so a level left out here only makes them cleaner
    input_levels: tuple = ()
    seed: int = 0
    checkpoint_every: int = 250

    def __post_init__(self):
        if self.target not in ("noisy", "clean"):
            raise ValueError(f"target={self.target!r}: expected 'noisy' (Noise2Noise) or 'clean'")
        if self.spp_weighting not in ("uniform", "sqrt"):
            raise ValueError(f"spp_weighting={self.spp_weighting!r}: expected 'uniform' or 'sqrt'")
        if self.noisy_target not in ("pooled", "pair"):
            raise ValueError(f"noisy_target={self.noisy_target!r}: expected 'pooled' or 'pair'")
        for name in ("steps", "batch", "crop"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}={getattr(self, name)}: must be >= 1")
        if not self.lr > 0:
            raise ValueError(f"lr={self.lr}: must be > 0")
        if self.noise_guide and not (self.variance and self.guided and self.kernel):
            raise ValueError(
                "noise_guide=True (--noise-guide) needs variance=True (--variance), guided kernels and "
                f"kernel > 0 (kernel={self.kernel}, guided={self.guided})"
            )
        if self.reflected_variance and not (self.variance and self.emission):
            raise ValueError(
                "reflected_variance=True (--reflected-variance) needs variance=True (--variance) and "
                f"emission=True (--emission) (variance={self.variance}, emission={self.emission})"
            )
        if any(int(s) < 1 for s in self.input_levels):
            raise ValueError(
                f"input_levels={tuple(self.input_levels)}: expected positive spp like (1, 4, 16, 64)"
            )
        if not 0.0 <= self.pooled_inputs <= 1.0:
            raise ValueError(f"pooled_inputs={self.pooled_inputs}: expected a share of crops in [0, 1]")


def check_input_levels(config: DenoiserConfig, input_spp) -> None:
    """Refuse, before any view is rendered, ``input_levels`` that the views will not have
    (``DataSpec.input_spp``, ``--input-spp``): ``training_batch`` would find out only after."""
    missing = sorted({int(s) for s in config.input_levels} - {int(s) for s in input_spp})
    if missing:
        raise ValueError(
            f"--input-levels {','.join(map(str, config.input_levels))}: {missing} spp are not among "
            f"--input-spp {','.join(map(str, input_spp))}; name levels the views render, or add them to "
            "--input-spp"
        )


def relative_l2(
    pred: torch.Tensor, target: torch.Tensor, eps: float = 0.01, weights: torch.Tensor | None = None
) -> torch.Tensor:
    """mean (f - y)^2 / (f_detached + eps)^2 (Lehtinen et al. 2018): minimised by f = E[y];
    ``weights`` (N,): each image's mean weighted, sum_n w_n l_n / N."""
    err = (pred - target) ** 2 / (pred.detach() + eps) ** 2
    return err.mean() if weights is None else (err.flatten(1).mean(1) * weights).mean()


def pooled_render(view: dict, half: str) -> np.ndarray:
    """The spp-weighted mean of one half's noisy renders, sum_s s x_s / sum_s s: an
    unbiased render of sum_s s samples per pixel, independent of the other half."""
    spps = spp_levels(view)
    return sum(s * view[f"noisy_{half}_{s}"] for s in spps) / sum(spps)


def pooled_variance(view: dict, half: str, kind: str = "variance") -> np.ndarray:
    """The variance of ``pooled_render``'s estimate: sum_s (s / S)^2 var_s, S = sum_s s
    (the renders are independent, each var_s the variance AOV of its own estimate;
    ``kind`` "reflected_variance": of the reflected radiance)."""
    spps = spp_levels(view)
    total = sum(spps)
    return sum((s / total) ** 2 * view[f"{kind}_{half}_{s}"] for s in spps)


def spp_levels(view: dict) -> list[int]:
    return sorted(int(k.split("_")[-1]) for k in view if k.startswith("noisy_a_"))


def _augment(tensors: dict, rng: np.random.Generator) -> dict:
    """One random flip / transpose of the crop (normals turned with it, for a camera
    looking down -z with +y up) and one permutation of the colour channels (light
    transport is independent per channel, so a permuted render is a render)."""
    out = dict(tensors)
    perm = torch.from_numpy(rng.permutation(3))
    for key in ("input", "target", "albedo"):
        out[key] = out[key][perm]
    n = out["normal"].clone()
    if rng.random() < 0.5:  # mirror left-right: x -> -x
        out = {k: v.flip(-1) for k, v in out.items()}
        n = n.flip(-1)
        n[0] = -n[0]
    if rng.random() < 0.5:  # mirror up-down: y -> -y
        out = {k: v.flip(-2) for k, v in out.items()}
        n = n.flip(-2)
        n[1] = -n[1]
    if rng.random() < 0.5:  # transpose: image x <-> y, world x <-> -y
        out = {k: v.transpose(-1, -2) for k, v in out.items()}
        n = n.transpose(-1, -2)[[1, 0, 2]] * torch.tensor([-1.0, -1.0, 1.0])[:, None, None]
    out["normal"] = n
    return out


def training_batch(views, config: DenoiserConfig, rng: np.random.Generator):
    """(features, target, loss weights (N,)) of a random batch: views, input spp, which half is the input,
    crop positions and augmentations are drawn from ``rng``. Noise2Noise targets are
    the other half's render of the same spp (``noisy_target="pair"``, Lehtinen et al.)
    or all of the other half's renders pooled (``"pooled"``: still noisy and independent
    of the input, at no extra rendering cost)."""
    levels = spp_levels(views[0])
    drawn = sorted({int(s) for s in config.input_levels}) or levels
    missing = sorted(set(drawn) - set(levels))
    if missing:
        raise ValueError(
            f"input_levels={tuple(drawn)}: the views have no renders at {missing} spp (they have "
            f"{levels}); render them with DataSpec(input_spp=...) / --input-spp, or leave them out"
        )
    norm = np.mean(np.sqrt(drawn))
    samples, weights = [], []
    for _ in range(config.batch):
        view = views[int(rng.integers(len(views)))]
        spp = int(rng.choice(drawn))
        # drawn only when asked, so runs without pooled inputs keep their random stream
        pooled = bool(config.pooled_inputs) and rng.random() < config.pooled_inputs
        spp = sum(levels) if pooled else spp
        weights.append(np.sqrt(spp) / norm if config.spp_weighting == "sqrt" else 1.0)
        mine, other = ("b", "a") if rng.random() < 0.5 else ("a", "b")
        h, w = view["albedo"].shape[:2]
        c = min(config.crop, h, w)
        y, x = int(rng.integers(h - c + 1)), int(rng.integers(w - c + 1))
        window = {
            k: a[y : y + c, x : x + c] for k, a in view.items() if isinstance(a, np.ndarray) and a.ndim == 3
        }
        if config.target == "clean":
            target = window["clean"]
        elif config.noisy_target == "pooled" or pooled:
            target = pooled_render(window, other)  # pooled on the crop only
        else:
            target = window[f"noisy_{other}_{spp}"]
        arrays = {
            "input": pooled_render(window, mine) if pooled else window[f"noisy_{mine}_{spp}"],
            "target": target,
            "albedo": window["albedo"],
            "normal": window["normal"],
        }
        if config.variance:
            kind = "reflected_variance" if config.reflected_variance else "variance"
            arrays["variance"] = (
                pooled_variance(window, mine, kind) if pooled else window[f"{kind}_{mine}_{spp}"]
            )
        if config.emission:  # both with the light seen directly kept out, as split_emission does
            arrays["input"] = np.maximum(arrays["input"] - window["emission"], 0.0)
            arrays["target"] = np.maximum(arrays["target"] - window["emission"], 0.0)
        crop = {k: torch.from_numpy(np.ascontiguousarray(a)).permute(2, 0, 1) for k, a in arrays.items()}
        samples.append(_augment(crop, rng) if config.augment else crop)
    batch = {k: torch.stack([s[k] for s in samples]) for k in samples[0]}
    target = sanitize(batch["target"], "color")
    feat = features(batch["input"], batch["albedo"], batch["normal"], batch.get("variance"))
    return feat, target, torch.tensor(weights, dtype=torch.float32)


def train_denoiser(
    views: list[dict],
    config: DenoiserConfig,
    out_dir=None,
    progress: bool = True,
    model: Denoiser | None = None,
    resume: bool = False,
) -> tuple[Denoiser, dict]:
    """Train on cached views (rendering.denoise.data); checkpoints go to out_dir atomically.
    ``resume``: continue from ``out_dir/checkpoint.pt``, which must hold a run of exactly
    this configuration (``steps`` included: it sets the learning-rate schedule)."""
    if not views:
        raise ValueError("no training views: generate some with rendering.denoise.data.load_views")
    if config.target == "clean" and not all("clean" in v for v in views):
        raise ValueError("target='clean' needs views with clean targets (DataSpec.clean_spp > 0)")
    if config.variance and not all(
        k.replace("noisy", "variance", 1) in v for v in views for k in v if k.startswith("noisy_")
    ):
        raise ValueError("variance=True needs views with variance AOVs (rendering.denoise.data.load_views)")
    if config.reflected_variance and not all(
        k.replace("noisy", "reflected_variance", 1) in v for v in views for k in v if k.startswith("noisy_")
    ):
        raise ValueError(
            "reflected_variance=True needs views with reflected-variance AOVs "
            "(rendering.denoise.data.load_views renders them)"
        )
    if config.emission and not all("emission" in v for v in views):
        raise ValueError(
            "emission=True needs views with the emission AOV (rendering.denoise.data.load_views)"
        )
    if resume and not out_dir:
        raise ValueError("resume=True needs the out_dir that holds the run's checkpoint.pt")
    torch.manual_seed(config.seed)
    model = model or Denoiser(
        config.widths,
        config.density,
        config.seed,
        config.kernel,
        config.demodulate,
        config.scales,
        config.guided,
        config.variance,
        config.noise_guide,
    )
    if config.crop % model.stride:
        raise ValueError(f"crop={config.crop}: must be a multiple of the model's stride {model.stride}")
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=config.lr, total_steps=config.steps, pct_start=0.1
    )
    rng = np.random.default_rng(config.seed)
    out_dir = Path(out_dir) if out_dir else None
    losses, first, before = [], 0, 0.0
    if resume:
        losses, first, before = _restore(out_dir / "checkpoint.pt", config, model, opt, sched, rng)
    t0 = time.perf_counter() - before
    model.train()
    with tqdm(
        range(first, config.steps),
        desc=f"train-denoiser ({config.target} targets)",
        disable=not progress,
        initial=first,
        total=config.steps,
    ) as bar:
        for step in bar:
            feat, target, weights = training_batch(views, config, rng)
            loss = relative_l2(model.radiance(feat), target, weights=weights)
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
                    model,
                    config,
                    step + 1,
                    losses,
                    out_dir / "checkpoint.pt",
                    time.perf_counter() - t0,
                    {"optimizer": opt.state_dict(), "schedule": sched.state_dict(), "rng": rng},
                )
    history = {"losses": losses, "seconds": time.perf_counter() - t0, "steps": config.steps}
    return model, history


def save_checkpoint(
    model: Denoiser,
    config: DenoiserConfig,
    step: int,
    losses,
    path: Path,
    seconds: float,
    training_state: dict | None = None,
) -> None:
    """The run so far, atomically; ``training_state`` (optimizer, schedule, the batch
    generator ``rng``) makes it resumable."""
    extra = {}
    if training_state:
        extra = {
            "optimizer": training_state["optimizer"],
            "schedule": training_state["schedule"],
            # the generator's state as JSON: its 128-bit integers are not weights-only pickles
            "rng": json.dumps(training_state["rng"].bit_generator.state),
        }
    atomic_save(
        {
            "kind": "mcnn-denoiser",
            "model": model.config(),
            "state": model.state_dict(),
            "train": asdict(config),
            "step": step,
            "losses": list(losses),
            "seconds": seconds,
            **extra,
        },
        path,
    )


def _same_config(saved, config: DenoiserConfig) -> list[str]:
    """The training settings in which a checkpoint's ``saved`` dict differs from ``config``
    (tuples and lists compare equal; a setting it predates counts at its default)."""
    saved = saved if isinstance(saved, dict) else {}
    defaults = asdict(DenoiserConfig())

    def norm(v):
        return list(v) if isinstance(v, (tuple, list)) else v

    return [k for k, v in asdict(config).items() if norm(saved.get(k, defaults[k])) != norm(v)]


def _restore(path: Path, config: DenoiserConfig, model, opt, sched, rng) -> tuple[list, int, float]:
    """Load a stopped run's state from ``path`` into model, optimizer, schedule and
    generator; returns (losses, step, seconds) so far."""
    if not path.is_file():
        raise FileNotFoundError(f"--resume: no checkpoint at {path}; train without --resume first")
    ck = _denoiser_checkpoint(path)
    differ = _same_config(ck.get("train"), config)
    if differ:
        shown = ", ".join(f"{k}={ck['train'].get(k)!r} (now {getattr(config, k)!r})" for k in differ)
        raise ValueError(
            f"{path}: --resume continues the run with its own settings, but {shown} differ; resume with "
            "the original values, or train anew into another --out"
        )
    if "optimizer" not in ck or "rng" not in ck:
        raise ValueError(
            f"{path}: a checkpoint written before resumable checkpoints (no optimizer state); train "
            "anew with --overwrite"
        )
    model.load_state_dict(ck["state"])
    opt.load_state_dict(ck["optimizer"])
    sched.load_state_dict(ck["schedule"])
    rng.bit_generator.state = json.loads(ck["rng"])
    return list(ck["losses"]), int(ck["step"]), float(ck["seconds"])


def finished_checkpoint(path, config: DenoiserConfig) -> dict | None:
    """The history of a finished training run with exactly this configuration, else None."""
    path = Path(path)
    if not path.is_file():
        return None
    ck = _denoiser_checkpoint(path)
    if _same_config(ck.get("train"), config) or ck.get("step") != config.steps:
        return None
    if "seconds" not in ck or "losses" not in ck:
        return None
    return {"losses": ck["losses"], "seconds": ck["seconds"], "steps": ck["step"]}


def _denoiser_checkpoint(path: Path) -> dict:
    hint = "train one with `mcnn-render train-denoiser`"
    ck = load_torch_file(path, "denoiser checkpoint", hint)
    if not isinstance(ck, dict) or ck.get("kind") != "mcnn-denoiser":
        raise ValueError(f"{path}: not an mcnn denoiser checkpoint ({hint})")
    return ck


def load_checkpoint(path) -> Denoiser:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such denoiser checkpoint")
    ck = _denoiser_checkpoint(path)
    try:
        # older checkpoints: one scale, no guides, no variance input
        model = Denoiser(**{"scales": 1, "guided": False, "variance": False, **ck["model"]})
        state = {
            k.replace("head.", "heads.0.", 1) if k.startswith("head.") else k: v
            for k, v in ck["state"].items()
        }
        model.load_state_dict(state)
    except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as err:
        raise ValueError(
            f"{path}: a damaged denoiser checkpoint ({type(err).__name__}: {str(err)[:200]}); train one "
            "with `mcnn-render train-denoiser`"
        ) from None
    bad = [
        name
        for name, p in model.state_dict().items()
        if p.is_floating_point() and not torch.isfinite(p).all()
    ]
    if bad:
        raise ValueError(f"{path}: non-finite values in {bad[0]} (a damaged denoiser checkpoint)")
    return model
