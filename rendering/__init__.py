"""rendering: the light-transport client of mcnn (may import mcnn, never the reverse).

scene (shapes, materials, camera, JSON), scenes (built-in), geometry (ray
intersection), sampler (independent, Owen-scrambled Sobol'), integrator (wavefront
path tracer with NEE, MIS and Russian roulette), film (EXR/PNG, metrics), bench
(convergence), cli (``mcnn-render``).
"""
