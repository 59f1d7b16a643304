"""The rendering client's salts for ``mcnn.qmc``'s counter-based hashes: each names one
independent stream of random numbers (``tests/test_imports.py`` checks that no salt of
``mcnn.qmc`` or of this module is used twice)."""

SALT_ROULETTE = 0x7A11  # tracer: Russian roulette (kept out of the QMC dimensions)
SALT_GUIDE_PATCH = 0x6D1D  # tracer: the point inside a Q-guide patch
SALT_GUIDE_TRAINING = 0x9E37  # render: the seed of a guide's training passes
SALT_DENOISER_LAYER = 0xD1A7  # denoiser: the paths and initialisation of each 1x1 layer
