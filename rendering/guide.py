"""The guide interface the tracer samples through, and the guides it knows.

A guide is what ``integrator.render`` (and the compiled core, ``rendering.kernel``) asks
for the next direction's distribution at a path vertex; it is trained in iterations
(``render``'s docstring): sample with it as it stands, ``record`` what the paths found,
``build`` after each training iteration. The kernel draws directions from
beta p_guide + (1 - beta) cos / pi and uses that pdf in the estimator and both MIS
weights, so an image is unbiased given the guide it sampled with. Unguided tracing is the
kernel without tables, which is the same as an SD-tree without data: its leaves have
beta = 0 (tested bit for bit).

Two guides: ``q-learning`` (``rendering.guiding.QGuide``, Dahm & Keller 2017: Q-values
on hemispheres of a hash grid, learned online from bootstrapped targets) and
``sd-tree`` (``rendering.sdtree.SDTreeGuide``, Mueller et al. 2017: a spatial binary
tree of directional quadtrees rebuilt after each iteration from Monte Carlo radiance).
"""

from __future__ import annotations

import inspect
from typing import Protocol

GUIDES = ("q-learning", "sd-tree")


class Guide(Protocol):
    """What the tracer uses of a guide."""

    kind: int  # the compiled core's code: 1 Q-guide, 2 SD-tree
    method: str  # one of GUIDES
    learning: bool  # whether the tracer records into it
    beta: float  # its share of sampled directions

    def tables(self) -> dict:
        """The arrays the compiled core samples from; fixed until the next record/build."""

    def record(self, out: dict) -> None:
        """Take a kernel call's ``out["records"]``."""

    def build(self, passes: int) -> None:
        """End of a training iteration of ``passes`` passes."""

    def snapshot(self):
        """The learnt state a round starts from, for ``merge``."""

    def merge(self, world, base) -> None:
        """Combine every rank's learning since ``base`` (identical result on every rank)."""

    def stats(self) -> dict:
        """method, cells/leaves, bytes, ..., for the render's JSON."""


def make_guide(method: str, scene, options: dict | None = None) -> Guide:
    """A fresh guide for ``scene``: ``method`` one of GUIDES; ``options`` may hold any
    guide's keyword arguments (each guide takes the ones it has; None: its default)."""
    from .guiding import QGuide
    from .sdtree import SDTreeGuide

    classes = {"q-learning": QGuide, "sd-tree": SDTreeGuide}
    if method not in classes:
        raise ValueError(f"guiding={method!r}: expected one of {', '.join(GUIDES)}")
    cls = classes[method]
    accepted = set(inspect.signature(cls.__init__).parameters) | set(
        inspect.signature(cls.for_scene).parameters
    )
    kw = {k: v for k, v in (options or {}).items() if k in accepted and v is not None}
    return cls.for_scene(scene, **kw)
