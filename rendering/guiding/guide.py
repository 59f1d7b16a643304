"""The guide interface the tracer samples through, each guide's options, and the factory.

A guide is what ``rendering.driver.render`` (and the compiled core,
``rendering.tracer.pathtracer_numba``) asks for the next direction's distribution at a
path vertex; it is trained in iterations (``render``'s docstring): sample with it as it
stands, ``record`` what the paths found, ``build`` after each training iteration. The
tracer draws directions from beta p_guide + (1 - beta) cos / pi and divides by that pdf
(both MIS weights take its cosine part, ``tracer.pathtracer.trace``), so an image is
unbiased given the guide it sampled with.
Unguided tracing is the path loop without tables, which is the same as an SD-tree without
data: its leaves have beta = 0 (tested bit for bit).

Three guides: ``q-learning`` (``qlearning.QGuide``, Dahm & Keller 2017: Q-values on
hemispheres of a hash grid, learned online from bootstrapped targets), ``sd-tree``
(``sdtree.SDTreeGuide``, Mueller et al. 2017: a spatial binary tree of directional
quadtrees rebuilt after each iteration from Monte Carlo radiance) and ``neural``
(``neural.NeuralGuide``: the Q-guide's records, and an mcnn path net that learns each
cell's distribution from them, baked into the Q-guide's tables after each iteration). Each reads its own
options dataclass with its own defaults (``options.QLearningOptions``,
``options.SDTreeOptions``); the command line's ``--guide-*`` flags are made from their fields.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol

from .neural import NeuralGuide
from .options import GUIDE_OPTIONS, GUIDES
from .qlearning import QGuide
from .sdtree import SDTreeGuide


class Guide(Protocol):
    """What the tracer uses of a guide."""

    kind: int  # the compiled core's specialisation: GUIDE_Q_LEARNING or GUIDE_SD_TREE
    method: str  # one of GUIDES
    learning: bool  # whether the tracer records into it
    beta: float  # its share of sampled directions
    options: object  # its options dataclass, as built

    def tables(self) -> dict:
        """kind, learning and the arrays the compiled core samples from; fixed until the next record/build."""

    def warm_up(self) -> None:
        """Compile (or load) whatever record / build call, before a render's clock starts."""

    def record(self, out: dict) -> None:
        """Take a kernel call's ``out["records"]``."""

    def build(self, passes: int) -> None:
        """End of a training iteration of ``passes`` passes."""

    def snapshot(self):
        """The learnt state a round starts from, for ``merge``."""

    def merge(self, world, base) -> None:
        """Combine every rank's learning since ``base`` (identical result on every rank)."""

    def stats(self) -> dict:
        """method, options, cells/leaves, bytes, ..., for the render's JSON."""


def guide_options(method: str, options=None):
    """``method``'s options dataclass from ``options``: an instance of it, or a dict of some of
    its fields (None values keep the default). A field another guide has but this one lacks
    is refused, naming the fields this guide takes."""
    if method not in GUIDE_OPTIONS:
        raise ValueError(f"guiding={method!r}: expected one of {', '.join(GUIDES)}")
    cls = GUIDE_OPTIONS[method]
    if isinstance(options, cls):
        return options
    if options is not None and not isinstance(options, dict):
        raise TypeError(f"options={options!r}: expected a {cls.__name__} or a dict of its fields")
    given = {k: v for k, v in (options or {}).items() if v is not None}
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(given) - fields)
    if unknown:
        raise ValueError(
            f"{method} has no option {', '.join(unknown)}: its options are {', '.join(sorted(fields))}"
        )
    return cls(**given)


def make_guide(method: str, scene, options=None) -> Guide:
    """A fresh guide for ``scene``: ``method`` one of GUIDES; ``options`` its options
    dataclass or a dict of its fields (``guide_options``)."""
    opts = guide_options(method, options)
    return {"q-learning": QGuide, "sd-tree": SDTreeGuide, "neural": NeuralGuide}[method].from_options(
        scene, opts
    )
