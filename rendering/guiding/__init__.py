"""Path guides: the interface and factory (``guide``), Q-learning (``qlearning``) and the
SD-tree of practical path guiding (``sdtree``), each with its numba part (``*_numba``)."""

from .guide import GUIDE_OPTIONS, GUIDES, Guide, QLearningOptions, SDTreeOptions, guide_options, make_guide

__all__ = [
    "GUIDES",
    "GUIDE_OPTIONS",
    "Guide",
    "QLearningOptions",
    "SDTreeOptions",
    "guide_options",
    "make_guide",
]
