"""The estimator: the torch reference core (``pathtracer``) and the compiled core
(``pathtracer_numba``), with ray intersection (``intersect``), direction sampling
(``directions``) and the samplers (``sampler``); each ``*_numba`` module is the numba
twin of the torch module of the same stem."""
