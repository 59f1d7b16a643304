"""Rendering benchmarks (``mcnn-render bench ...``): convergence (RMSE against spp and time,
per sampler and strategy, and the tracer against Mitsuba 3: ``convergence``, ``tracer``,
``samplers``, ``mitsuba_peer``), guiding (each guide against BSDF+NEE (MIS) path tracing, at
equal spp ``guiding`` or equal time ``guiding_time``; one guide's options ``guide_options``),
denoise (the denoisers on held-out views ``denoise``, on the built-in cameras
``denoise_scenes``) and processes (rendering across ranks). Each writes under ``runs/``
unless its ``--out`` names another folder.

For each scene, a high-spp reference (MIS, independent sampler, its own seed) is
rendered once and cached outside git (``$XDG_CACHE_HOME/mcnn/render``); then every
(sampler, strategy, spp) renders with seed 1 and is compared with it. The slope of
log RMSE against log spp is fitted per curve (plain Monte Carlo: -0.5). The
throughput target is measured separately on cornell-box at 256x256, max depth 8.
"""
