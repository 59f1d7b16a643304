"""Rendering: the settings, the core a render runs on, and the driver of both cores.

``render`` traces passes over all pixels on the compiled core (``rendering.tracer.pathtracer_numba``) or
the torch core (``rendering.tracer.pathtracer.trace``, the reference; both implement the same
estimator, described there), trains a learning guide (``rendering.guiding.guide``) in
iterations and combines them, spends a time budget, and splits the passes across ranks.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import torch
from tqdm.auto import tqdm

from mcnn.distributed import World, current_world
from mcnn.qmc import derive_seed

from . import schedule
from .guiding.options import GUIDE_Q_LEARNING, GUIDE_SD_TREE
from .salts import SALT_GUIDE_TRAINING
from .scene.packed import PackedScene, pack
from .tracer.pathtracer import trace
from .tracer.sampler import make_sampler

STRATEGIES = ("mis", "nee", "bsdf")
CORES = ("auto", "numba", "torch")
COMPILED_PATHS_PER_CALL = 1 << 20  # ~0.4 s a call: Ctrl-C (checked between calls) stops a render at once
LEARNING_PATHS_PER_CALL, LEARNING_PASSES_PER_CALL = 1 << 15, 8
RECORDING_PATHS_PER_CALL = 1 << 18


def numba_available() -> bool:
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def resolve_core(settings, guide) -> str:
    """The core a render runs on: numba when it is installed (``auto``), else torch."""
    sd_tree = guide is not None and guide.kind == GUIDE_SD_TREE
    if settings.core == "torch" or (settings.core == "auto" and not numba_available()):
        if sd_tree:
            raise ValueError(
                f"the SD-tree guide runs on the compiled core only (core={settings.core!r}"
                f"{', numba is not installed' if not numba_available() else ''}): pip install numba, "
                "use core='numba' or 'auto', or guide with q-learning"
            )
        return "torch"
    if not numba_available():
        raise ValueError("core='numba' needs numba (pip install numba); or use core='torch'")
    return "numba"


@dataclass
class RenderSettings:
    width: int = 256  # image columns
    height: int = 256  # image rows; row 0 is the top of the picture
    spp: int = 64  # samples (camera paths) per pixel
    max_depth: int = 8  # bounces (path segments after the camera ray)
    rr_depth: int = 3  # bounces before Russian roulette starts
    strategy: str = "mis"  # "mis", "nee" or "bsdf"
    sampler: str = "sobol"  # "sobol" or "independent"
    seed: int = 0
    wavefront: int = 1 << 17  # camera paths traced together (bounds memory)
    core: str = "auto"  # "numba" (compiled, tracer.pathtracer_numba), "torch" (tracer.pathtracer), "auto"

    def __post_init__(self):
        for name in ("width", "height", "spp", "wavefront"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}={getattr(self, name)}: must be >= 1")
        if self.max_depth < 0 or self.rr_depth < 0:
            raise ValueError(f"max_depth={self.max_depth}, rr_depth={self.rr_depth}: must be >= 0")
        if self.strategy not in STRATEGIES:
            raise ValueError(f"strategy={self.strategy!r}: expected one of {', '.join(STRATEGIES)}")
        if self.core not in CORES:
            raise ValueError(f"core={self.core!r}: expected one of {', '.join(CORES)}")


@dataclass
class RenderResult:
    image: torch.Tensor  # (H, W, 3) float64 mean radiance
    albedo: torch.Tensor  # (H, W, 3) first-hit reflectance
    normal: torch.Tensor  # (H, W, 3) first-hit shading normal
    stats: dict
    emission: torch.Tensor | None = None  # (H, W, 3) the emission seen directly (part of image)
    variance: torch.Tensor | None = None  # (H, W, 3) variance of each pixel's estimate (``_pixel_variance``)
    # (H, W, 3) the same for its reflected radiance, image - emission (what the denoiser filters)
    reflected_variance: torch.Tensor | None = None


def render(
    scene,
    settings: RenderSettings,
    progress: bool = False,
    guide=None,
    world: World | None = None,
    time_budget: float | None = None,
    train_only: bool = False,
    fallback: bool = True,
    balance: bool = False,
    stop=None,
) -> RenderResult:
    """Progressive render: ``spp`` passes over all pixels, each traced in wavefront chunks;
    with ``time_budget`` (seconds), passes until the budget is spent instead (rounds of
    one pass per rank; ``settings.spp`` is then ignored and ``stats["spp"]`` says how many).

    A learning ``guide`` (``QGuide`` or ``SDTreeGuide``: tables / record / build) is
    trained in iterations (Mueller et al. 2017): iteration k traces 1, 1, 2, 4, ... passes sampling
    from the guide as it stands, records into it, and ends with ``guide.build``; the last
    iteration, frozen, gets the rest, at least half the passes (or of the time budget:
    training stops when the next iteration would end after half the budget). Within a
    time budget the guide has to pay for itself (``fallback``, on by default): the render
    starts with an unguided probe of 2 passes; when training ends, a few frozen guided
    and unguided passes alternate, and where the guide is the less efficient (relative
    variance per pass times seconds per pass) the rest of the budget is traced unguided
    (``_iterations``). ``balance`` (within a time budget): training also stops where it
    stops paying, Mueller et al.'s balance of learning and rendering (``schedule.balanced``). The image
    combines the iterations' images weighted by the inverse of their variance (the mean
    over pixels of the per-pixel sample variance over passes, of the mean-of-RGB
    radiance), ``_combine``; without a learning guide it is the plain mean of all passes.
    ``train_only``: every iteration trains and builds, none is frozen (``train_guide``).

    Sums are float64; every chunk is checked for NaN/Inf before it reaches the film.
    Across ranks (``world``, default the initialised process group): rank r traces the
    passes (sample indices) r, r + size, ... in rounds of the same length on every
    rank; the film sums and counters are all-reduced at the end, so the image equals
    one process's up to the order of the float64 sums. A learning guide is merged
    after every round (``merge``), so every rank samples from the same guide.
    Stats: ``samples_per_second`` (camera paths), ``rays_per_second`` (camera and
    bounce rays, shadow rays not counted), ``zero_contribution_fraction`` (paths whose
    radiance is 0 in every channel), ``mean_path_length`` (surface hits after the
    first, per camera path), ``iterations`` (of each: passes, seconds, the path loop's
    ``kernel_seconds``, this rank's bounce ``segments``, weight, whether it sampled the
    guide, its noise per pass),
    ``guided_final`` (whether the final iteration sampled the guide; None without one).

    ``stop`` (a ``threading.Event``, set e.g. by a SIGINT handler): the render ends after
    the round of passes in flight and returns what it has, ``stats["partial"]`` True
    (``spp`` the passes done, ``spp_asked`` the passes asked); a stop before the first pass
    is a KeyboardInterrupt (nothing to keep).
    """
    world = world or current_world()
    run = _Run(pack(scene), resolve_core(settings, guide), settings, guide, world, fallback, balance)
    run.stop = stop
    if run.core == "numba":
        import numba

        from .tracer.pathtracer_numba import warm_up

        numba.set_num_threads(min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS))
        # the JIT's first calls are reported apart (stats["compile_seconds"]): the path loop of
        # this guide's kind, and what the guide's record / build call
        warm_up(run.packed.compiled, settings, None if guide is None else guide.tables())
        if guide is not None and fallback and time_budget is not None:
            warm_up(run.packed.compiled, settings, None)  # the unguided probe's loop
        if guide is not None and type(guide) not in _GUIDE_WARM_SECONDS:
            t = time.perf_counter()
            guide.warm_up()
            _GUIDE_WARM_SECONDS[type(guide)] = time.perf_counter() - t
    pixels = settings.width * settings.height
    albedo = torch.zeros(pixels, 3, dtype=torch.float64)
    normal = torch.zeros(pixels, 3, dtype=torch.float64)
    emission = torch.zeros(pixels, 3, dtype=torch.float64)
    run.aovs = (albedo, normal, emission)
    run.t0 = time.perf_counter()
    trains = guide is not None and guide.learning
    try:
        with tqdm(
            total=None if time_budget is not None else settings.spp,
            desc="passes",
            disable=not (progress and world.is_main),
        ) as run.bar:
            iterations = _iterations(run, time_budget, train_only)
    finally:  # the guide learns again (it was frozen for the final iteration)
        if trains:
            guide.learning = True
    done = sum(it["passes"] for it in iterations)
    zero, segments = run.counts
    if world.active:
        for film in (albedo, normal, emission):
            world.all_reduce(film)
        zero, segments = (int(v) for v in world.all_reduce(torch.tensor([zero, segments], dtype=torch.int64)))
    seconds = time.perf_counter() - run.t0
    if done == 0 and run.stopped:
        raise KeyboardInterrupt("stopped before the first pass: nothing to keep")
    if done == 0:
        raise ValueError(f"time_budget={time_budget}: no pass fits; give at least the time of one pass")
    image, weights, variance = _combine(iterations)
    paths = pixels * done
    rays = paths + segments  # camera rays plus one ray per bounce (shadow rays not counted)
    shape = (settings.height, settings.width, 3)
    normal = normal / torch.linalg.norm(normal, dim=1, keepdim=True).clamp(min=1e-12)
    stats = {
        "seconds": seconds,
        "spp": done,
        "passes": done,
        "time_budget": time_budget,
        "width": settings.width,
        "height": settings.height,
        "samples_per_second": paths / seconds,
        "rays_per_second": rays / seconds,
        "zero_contribution_fraction": zero / paths,
        "mean_path_length": segments / paths,
        "max_depth": settings.max_depth,
        "strategy": settings.strategy,
        "sampler": settings.sampler,
        "seed": settings.seed,
        "world_size": world.size,
        "core": run.core,
        "compile_seconds": _compile_seconds(guide) if run.core == "numba" else None,
        "iterations": [
            {
                "passes": it["passes"],
                "seconds": it["seconds"],
                "kernel_seconds": it["kernel_seconds"],
                "segments": it["segments"],
                "weight": w,
                "guided": it["guided"],
                **_iteration_noise(it, image),
            }
            for it, w in zip(iterations, weights)
        ],
        "guided_final": None if guide is None else iterations[-1]["guided"],
        "guiding": None if guide is None else guide.stats(),
        "partial": run.stopped,
        "spp_asked": None if time_budget is not None else settings.spp,
    }
    return RenderResult(
        image.reshape(shape),
        (albedo / done).reshape(shape),
        normal.reshape(shape),
        stats,
        (emission / done).reshape(shape),
        variance[0, :, None].expand(-1, 3).reshape(shape),
        variance[1, :, None].expand(-1, 3).reshape(shape),
    )


@dataclass
class _Run:
    """What one render's passes share: the packed scene, the core, settings, guide and ranks;
    the AOV films, the counters (zero-contribution paths, bounce segments), the clock and
    the progress bar."""

    packed: PackedScene
    core: str
    settings: RenderSettings
    guide: object
    world: World
    fallback: bool = True  # within a time budget, trace unguided where the frozen guide does not pay
    balance: bool = False  # within a time budget, stop training where it stops paying (``schedule.balanced``)
    aovs: tuple = ()
    counts: list = dataclasses.field(default_factory=lambda: [0, 0])
    t0: float = 0.0
    bar: object = None
    stop: object = None  # a threading.Event: end after the round in flight (``render``'s ``stop``)
    stopped: bool = False  # the render ended early on ``stop``: its image holds the passes done

    def should_stop(self) -> bool:
        """Whether ``stop`` is set on any rank (every rank then ends after the same round)."""
        if self.stop is None:
            return False
        flag = torch.tensor([int(self.stop.is_set())], dtype=torch.int64)
        self.stopped = self.stopped or int(self.world.all_reduce(flag)) > 0
        return self.stopped


def _iterations(run: _Run, time_budget: float | None, train_only: bool) -> list[dict]:
    """The render's iterations (one without a learning guide): each one's film sums,
    passes, seconds (the guide's build counted in the next one's), ``kernel_seconds`` (the
    path loop's calls alone) and whether it sampled the guide (``guided``).

    Within a time budget a learning guide has to pay (``run.fallback``): the first
    ``schedule.PROBE_PASSES`` passes are traced unguided, a probe of unguided tracing (the guide
    learns from the passes after it); when training ends, the frozen guide and unguided
    tracing trace a few passes each, alternating (``_duel``: a quarter of the last training
    iteration's passes, 2 to ``schedule.DUEL_ROUNDS``), ``schedule.pays`` compares their efficiency, and
    the final iteration samples the guide only where it pays. Training iterations are
    not judged: a guide early in its training is no measure of the trained one (on the
    door ajar, guides that end at 0.25-0.6x of unguided's error were less efficient than
    unguided tracing after their first iterations).
    """
    guide, settings = run.guide, run.settings
    trains = guide is not None and guide.learning
    probe = trains and run.fallback and time_budget is not None and not train_only
    iterations, done, pays = [], 0, True
    if probe:
        guide.learning = False
        iterations.append(_iteration(run, iterations, done, schedule.PROBE_PASSES, None, use_guide=False))
        done += iterations[-1]["passes"]
    while not run.stopped:
        passes, final = schedule.next_iteration(
            done, settings.spp, time_budget, run.t0, iterations, trains, run.world, run.balance
        )
        if train_only:  # 1, 1, 2, 4, ... passes up to spp, every one learning
            passes, final = min(max(done, 1), settings.spp - done), False
        if trains:
            guide.learning = not final
        if final and probe:  # the frozen guide against unguided tracing, side by side
            rounds = min(max(schedule.PROBE_PASSES, iterations[-1]["passes"] // 4), schedule.DUEL_ROUNDS)
            guided, unguided = _duel(run, iterations, done, rounds)
            iterations += [guided, unguided]
            done += guided["passes"] + unguided["passes"]
            if run.stopped:  # no duel to judge
                return iterations
            training = iterations[1:-2] or iterations  # (a budget too short to train: none)
            pays = schedule.pays(guided, [iterations[0], unguided], training, run.world)
        film = _iteration(run, iterations, done, passes, time_budget if final else None, use_guide=pays)
        iterations.append(film)
        done += film["passes"]
        if final or run.stopped:
            return iterations
        guide.build(film["passes"])
        if train_only and done >= settings.spp:
            return iterations
    return iterations  # stopped (``render``'s ``stop``) after the probe


def _iteration(run: _Run, iterations: list, first: int, passes, time_budget, use_guide: bool) -> dict:
    """``_trace_passes`` timed: its film sums with ``seconds`` (since the last iteration
    ended) and ``guided``."""
    film = _trace_passes(run, first, passes, time_budget, use_guide)
    film["seconds"] = time.perf_counter() - run.t0 - sum(it["seconds"] for it in iterations)
    film["guided"] = use_guide and run.guide is not None
    return film


def _duel(run: _Run, iterations: list, first: int, rounds: int) -> list[dict]:
    """The frozen guide against unguided tracing: ``rounds`` rounds of one pass per rank of
    each, alternating, so that both meet the same load on the machine; two iterations
    (guided, unguided) of ``rounds`` passes per rank each, the passes from ``first`` on."""
    size, t0 = run.world.size, time.perf_counter()
    sums = [None, None]
    seconds = [0.0, 0.0]
    for j in range(rounds):
        for side, guided in enumerate((True, False)):
            t = time.perf_counter()
            film = _trace_passes(run, first + (2 * j + side) * size, size, None, guided)
            seconds[side] += time.perf_counter() - t
            if sums[side] is None:
                sums[side] = film
            else:
                for key in ("L", "L2", "R", "R2", "passes", "kernel_seconds", "segments"):
                    sums[side][key] = sums[side][key] + film[key]
    spent = time.perf_counter() - t0 - sum(seconds)  # between the calls: shared alike
    for side, guided in enumerate((True, False)):
        sums[side]["seconds"] = seconds[side] + spent / 2
        sums[side]["guided"] = guided
    sums[0]["seconds"] += t0 - run.t0 - sum(it["seconds"] for it in iterations)  # since the last iteration
    return sums


def _trace_passes(run: _Run, first: int, passes, time_budget: float | None, use_guide: bool = True) -> dict:
    """One iteration: the passes (sample indices) [first, first + passes) of every rank, or
    within ``time_budget`` rounds from ``first`` until it is spent, sampling the guide
    unless ``use_guide`` is False; returns its film sums (L (pixels, 3), L2 (pixels,),
    all-reduced across ranks), its number of passes, this rank's ``kernel_seconds`` and its
    bounce ``segments`` (surface hits after the camera ray's)."""
    settings, world = run.settings, run.world
    guide = run.guide if use_guide else None
    sampler = make_sampler(settings.sampler, settings.seed)
    pixels = settings.width * settings.height
    L = torch.zeros(pixels, 3, dtype=torch.float64)
    L2, R, R2 = (torch.zeros(pixels, dtype=torch.float64) for _ in range(3))
    films = (L, L2, R, R2, *run.aovs)
    # a wavefront holds whole passes when the image is small, else a slice of one pass
    per_chunk = max(1, settings.wavefront // pixels)
    learning = guide is not None and guide.learning
    if run.core == "numba":  # memory per pixel, not per path: rounds of ~4 M paths (progress, merging),
        # or of <= 2^15 paths and 8 passes while a Q-guide learns (its records are applied after
        # every call, and Q-learning bootstraps: targets read the Q earlier calls left), or of
        # <= 2^18 paths while an SD-tree records (the records' memory)
        if learning and guide.kind == GUIDE_Q_LEARNING:
            per_chunk = min(LEARNING_PASSES_PER_CALL, max(1, LEARNING_PATHS_PER_CALL // pixels))
        elif learning:
            per_chunk = max(1, RECORDING_PATHS_PER_CALL // pixels)
        else:
            per_chunk = max(per_chunk, COMPILED_PATHS_PER_CALL // pixels)
    merging = learning and world.active
    done, kernel, segments = 0, [0.0], 0
    for ids, round_passes in _rounds(first, passes, per_chunk, world, time_budget, run.t0):
        if run.should_stop():
            break
        base = guide.snapshot() if merging else None
        for start in range(0, pixels if ids.numel() else 0, settings.wavefront):
            stop = min(start + settings.wavefront, pixels)
            if run.core == "numba":
                c = _trace_compiled(run.packed.compiled, settings, start, stop, ids, films, guide, kernel)
            else:
                t = time.perf_counter()
                c = _trace_torch(run.packed, settings, start, stop, ids, sampler, guide, films)
                kernel[0] += time.perf_counter() - t
            run.counts[0], run.counts[1] = run.counts[0] + c[0], run.counts[1] + c[1]
            segments += c[1]
        if merging:
            guide.merge(world, base)
        done += round_passes
        run.bar.update(round_passes)
    if world.active:
        for film in (L, L2, R, R2):
            world.all_reduce(film)
    return {
        "L": L,
        "L2": L2,
        "R": R,
        "R2": R2,
        "passes": done,
        "kernel_seconds": kernel[0],
        "segments": segments,
    }


def _combine(iterations: list[dict]) -> tuple[torch.Tensor, list[float], torch.Tensor]:
    """The image of the iterations, weighted by the inverse of their variance (Mueller,
    "Practical Path Guiding in Production", 2019): pixel p takes iteration k with weight
    n_k / v_k, v_k the variance per pass, estimated as the mean over the *other* pixels
    of the unbiased sample variance over the n_k passes of the mean-of-RGB radiance.
    Leaving p out keeps p's weights independent of p's own samples: weights from the
    samples they weight favour iterations that came out dark (a biased image: the
    results page has the measurement). Few passes underestimate a heavy-tailed variance
    (2 passes of a dark image look noiseless), so v_k is raised to the largest v_j of the
    later iterations of its kind, guided or unguided (the guide does not get worse with
    training); iterations of one pass get no weight, and
    a pixel without any weight (or an image of one pixel) takes the plain mean of all
    passes. Returns (image (pixels, 3), each iteration's weight averaged over pixels,
    the variances of each pixel's estimate (2, pixels), ``_pixel_variance``)."""
    traced = [k for k, it in enumerate(iterations) if it["passes"] > 0]  # a budget can end one empty
    if len(traced) < len(iterations):
        image, w, variance = _combine([iterations[k] for k in traced])
        weights = [0.0] * len(iterations)
        for k, wk in zip(traced, w):
            weights[k] = wk
        return image, weights, variance
    n = torch.tensor([float(it["passes"]) for it in iterations], dtype=torch.float64)
    flat = torch.stack([it["L"] / it["passes"] for it in iterations])  # (K, P, 3) iteration images
    pixels = flat.shape[1]
    if len(iterations) < 2 or pixels < 2:
        plain = (flat * n[:, None, None]).sum(0) / n.sum()
        w = (n / n.sum())[:, None].expand(-1, pixels)
        return plain, (n / n.sum()).tolist(), _pixel_variance(iterations, w)
    s2 = torch.stack([schedule.sample_variance(it) for it in iterations])  # (K, P)
    v = (s2.sum(1, keepdim=True) - s2) / (pixels - 1)  # leave-one-out variance per pass
    later: dict = {}  # guided or not -> the variance the next such iteration was raised to
    for k in reversed(range(len(iterations))):  # v_k >= v_j of the later ones of its kind
        kind = iterations[k].get("guided", True)
        if kind in later:
            v[k] = torch.where(v[k] > 0, torch.maximum(v[k], later[kind]), v[k])
            later[kind] = torch.where(v[k] > 0, v[k], later[kind])
        else:
            later[kind] = v[k]
    w = torch.where(v > 0, n[:, None] / v.clamp(min=1e-300), 0.0)  # (K, P)
    none = w.sum(0) <= 0
    w[:, none] = n[:, None]
    w = w / w.sum(0, keepdim=True)
    return (w[:, :, None] * flat).sum(0), w.mean(1).tolist(), _pixel_variance(iterations, w)


def _pixel_variance(iterations: list[dict], w: torch.Tensor) -> torch.Tensor:
    """(2, P) the variance of each pixel's estimate sum_k w_k x_k (w (K, P), x_k iteration k's
    mean of n_k passes), sum_k w_k^2 s_k^2 / n_k, with s_k^2 the unbiased sample variance over
    the n_k passes of the pixel's mean-of-RGB radiance (row 0) and of its reflected radiance,
    the radiance less the emission seen directly (row 1: what the denoiser filters; the two
    differ where a light's edge crosses a pixel), the weights held fixed. An iteration of one
    pass has no sample variance: its second moment stands in (an upper bound, E[x^2] >=
    Var x), so a 1-spp render still says where it is noisy."""
    out = torch.zeros(2, w.shape[1], dtype=torch.float64)
    for k, it in enumerate(iterations):
        m = it["passes"]
        for row, (reflected, second) in enumerate(((False, "L2"), (True, "R2"))):
            s2 = schedule.sample_variance(it, reflected) if m >= 2 else it[second] / max(m, 1)
            out[row] += w[k] ** 2 * s2 / max(m, 1)
    return out


def _iteration_noise(iteration: dict, image: torch.Tensor) -> dict:
    """An iteration's noise per pass, the mean over pixels of its passes' unbiased sample
    variance s^2 of the mean-of-RGB radiance: ``variance_per_pass`` (absolute) and
    ``relative_variance_per_pass`` (s^2 / (m^2 + 0.01), m the pixel's value in ``image``, the
    weighting of relMSE); None for an iteration of fewer than two passes."""
    if iteration["passes"] < 2:
        return {"variance_per_pass": None, "relative_variance_per_pass": None}
    s2 = schedule.sample_variance(iteration)
    m = image.mean(1)
    return {
        "variance_per_pass": float(s2.mean()),
        "relative_variance_per_pass": float((s2 / (m * m + 0.01)).mean()),
    }


def _rounds(first: int, passes, per_chunk: int, world: World, time_budget: float | None, t0: float):
    """(this rank's sample indices, passes of all ranks) per round, the same number of
    rounds on every rank: rank r takes the passes first + r, first + r + size, ... of
    [first, first + passes). Within a time budget, rounds of one pass per rank run until
    any rank has spent the budget (one all-reduce per round, so every rank stops after the
    same round)."""
    if time_budget is None:
        mine = torch.arange(world.rank, passes, world.size)
        for start in range(0, math.ceil(math.ceil(passes / world.size) / per_chunk) * per_chunk, per_chunk):
            ids = mine[start : start + per_chunk]
            # passes j * size + r of every rank r for j in [start, start + per_chunk), below passes
            yield first + ids, min(passes, (start + per_chunk) * world.size) - min(passes, start * world.size)
        return
    if not (math.isfinite(time_budget) and time_budget > 0):
        raise ValueError(f"time_budget={time_budget}: expected a positive number of seconds")
    k = 0
    while True:
        spent = torch.tensor([time.perf_counter() - t0 >= time_budget], dtype=torch.int64)
        if int(world.all_reduce(spent)) > 0:
            return
        yield torch.tensor([first + k * world.size + world.rank]), world.size
        k += 1


# what each pass adds up, per pixel: the iteration's radiance, its squared mean of RGB, the
# mean of RGB of its reflected radiance (L less the emission seen directly) and its square; the AOVs
FILMS = ("L", "L2", "R", "R2", "albedo", "normal", "emission")


def _trace_torch(packed, settings, start, stop, ids, sampler, guide, films) -> tuple[int, int]:
    """Pixels [start, stop) x samples ``ids`` on the torch core (one wavefront), into ``films``."""
    pixel = torch.arange(start, stop).repeat(ids.numel())
    sample = ids.repeat_interleave(stop - start)
    out = trace(packed, settings, pixel, sample, sampler, guide)
    out["L2"] = out["L"].mean(1) ** 2
    out["R"] = (out["L"] - out["emission"]).mean(1)
    out["R2"] = out["R"] ** 2
    finite = torch.isfinite(out["L"]).all(1)
    if not finite.all():
        bad = int(pixel[~finite][0])
        raise RuntimeError(
            f"non-finite radiance at pixel {bad} (row {bad // settings.width}, "
            f"column {bad % settings.width}), sample {int(sample[~finite][0])}"
        )
    for film, key in zip(films, FILMS):
        film.index_add_(0, pixel, out[key])
    return int((out["L"].max(dim=1).values <= 0).sum()), int(out["length"].sum())


def _trace_compiled(compiled, settings, start, stop, ids, films, guide=None, kernel=None) -> tuple[int, int]:
    """Pixels [start, stop) x samples ``ids`` on the compiled core, added into ``films``; a
    learning guide is updated from the call's records afterwards. ``kernel``: a list whose
    first item the call's seconds (the path loop and its records' compaction) are added to."""
    from .tracer.pathtracer_numba import trace_pixels

    tables = None if guide is None else guide.tables()
    t = time.perf_counter()
    out = trace_pixels(compiled, settings, torch.arange(start, stop).numpy(), ids.numpy(), tables)
    if kernel is not None:
        kernel[0] += time.perf_counter() - t
    if "records" in out:
        guide.record(out)
    finite = torch.isfinite(torch.from_numpy(out["L"])).all(1)
    if not finite.all():
        bad = start + int(torch.nonzero(~finite)[0])
        raise RuntimeError(
            f"non-finite radiance at pixel {bad} (row {bad // settings.width}, column {bad % settings.width})"
        )
    for film, key in zip(films, FILMS):
        film[start:stop] += torch.from_numpy(out[key])
    return int(out["zero"].sum()), int(out["segments"].sum())


_GUIDE_WARM_SECONDS: dict = {}  # guide class -> seconds of its first warm_up in this process


def _compile_seconds(guide) -> float:
    """This process's first-call seconds of the path loop a render of ``guide`` runs (its
    compile, or its load from numba's cache) and of the guide's own numba code."""
    from .guiding.options import GUIDE_NONE
    from .tracer.pathtracer_numba import compile_seconds

    kind = GUIDE_NONE if guide is None else guide.kind
    return (compile_seconds(kind) or 0.0) + _GUIDE_WARM_SECONDS.get(type(guide), 0.0)


def train_guide(
    scene, settings: RenderSettings, guide, spp: int, progress: bool = False, world: World | None = None
) -> dict:
    """Trace ``spp`` passes only to train ``guide``, then freeze it; returns their stats.

    The passes use their own seed (derived from ``settings.seed``), so the image
    rendered afterwards with the frozen guide holds none of the training samples.
    """
    if spp < 1:
        raise ValueError(f"guide training spp={spp}: must be >= 1")
    training = dataclasses.replace(settings, spp=spp, seed=derive_seed(settings.seed, SALT_GUIDE_TRAINING))
    guide.learning = True
    stats = render(scene, training, progress=progress, guide=guide, world=world, train_only=True).stats
    guide.learning = False
    return {"spp": stats["spp"], "seconds": stats["seconds"]}
