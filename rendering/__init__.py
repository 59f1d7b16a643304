"""rendering: the light-transport client of mcnn (may import mcnn, never the reverse).

* ``scene`` (shapes, materials, camera, JSON), ``scenes`` (the built-in scenes);
* ``geometry`` (ray intersection), ``sampler`` (independent, Owen-scrambled Sobol');
* ``integrator`` (wavefront path tracer with NEE, MIS and Russian roulette);
* ``guiding`` (the Q-learning path guide), ``film`` (EXR/PNG I/O, tonemap, metrics);
* ``denoise/`` (the Noise2Noise denoiser: model, data, train, export, bench);
* ``bench/`` (convergence and guiding benchmarks), ``cli`` (``mcnn-render``).
"""
