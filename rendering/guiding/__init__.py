"""Path guides: each guide's options and kinds (``options``), the interface and factory
(``guide``), Q-learning (``qlearning``), the SD-tree of practical path guiding
(``sdtree``), each with its numba part (``*_numba``), and the neural guide (``neural``:
an mcnn path net over the Q-guide's cells, sampled through the Q-guide's tables)."""

from .guide import Guide, guide_options, make_guide
from .options import GUIDE_OPTIONS, GUIDES, NeuralOptions, QLearningOptions, SDTreeOptions

__all__ = [
    "GUIDES",
    "GUIDE_OPTIONS",
    "Guide",
    "NeuralOptions",
    "QLearningOptions",
    "SDTreeOptions",
    "guide_options",
    "make_guide",
]
