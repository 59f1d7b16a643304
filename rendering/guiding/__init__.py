"""Path guides: each guide's options and kinds (``options``), the interface and factory
(``guide``), Q-learning (``qlearning``) and the SD-tree of practical path guiding
(``sdtree``), each with its numba part (``*_numba``)."""

from .guide import Guide, guide_options, make_guide
from .options import GUIDE_OPTIONS, GUIDES, QLearningOptions, SDTreeOptions

__all__ = [
    "GUIDES",
    "GUIDE_OPTIONS",
    "Guide",
    "QLearningOptions",
    "SDTreeOptions",
    "guide_options",
    "make_guide",
]
