"""Each guide's options (a dataclass per guide, with its own defaults) and the guide kinds
the compiled core is specialised for. ``--guide-*`` flags are made from these fields."""

from __future__ import annotations

from dataclasses import dataclass, field

# the compiled core's specialisations (``pathtracer_numba.path_loop``): one per guide kind
GUIDE_NONE, GUIDE_Q_LEARNING, GUIDE_SD_TREE = 0, 1, 2


@dataclass(frozen=True)
class QLearningOptions:
    """``q-learning``'s options (``qlearning.QGuide``)."""

    beta: float = field(
        default=0.5, metadata={"help": "share of directions the guide draws (the rest: cosine sampling)"}
    )
    cell_size: float | None = field(
        default=None, metadata={"help": "hash-grid cell edge, scene units (None: the scene's extent / 8)"}
    )
    rows: int = field(default=8, metadata={"help": "patch rows of each hemisphere"})
    cols: int = field(default=16, metadata={"help": "patch columns of each hemisphere"})
    alpha: float | None = field(
        default=None, metadata={"help": "constant learning rate (None: 1 / (1 + visits), the running mean)"}
    )
    product: bool = field(
        default=True,
        metadata={"help": "sample patches ~ Q_k C_k (the Lambertian integrand) instead of ~ Q_k"},
    )
    prior_visits: float = field(
        default=4.0, metadata={"help": "visits of the cell mean a patch is shrunk towards"}
    )
    decay: float = field(
        default=1.0,
        metadata={
            "help": "share of its visits a patch keeps after each training iteration (1: the running "
            "mean of every target; < 1 forgets the early, darker bootstrapped targets)"
        },
    )


@dataclass(frozen=True)
class SDTreeOptions:
    """``sd-tree``'s options (``sdtree.SDTreeGuide``)."""

    beta: float = field(
        default=0.3, metadata={"help": "share of directions the guide draws where its tree holds data"}
    )
    spatial_threshold: float = field(
        default=4000.0, metadata={"help": "a leaf is halved above this many x sqrt(passes) records"}
    )
    rho: float = field(default=0.01, metadata={"help": "energy share above which a quadrant splits"})
    max_depth: int = field(default=20, metadata={"help": "quadtree levels"})
    product: bool = field(
        default=True, metadata={"help": "learn L cos (the Lambertian integrand) instead of L"}
    )
    direct: bool = field(
        default=False,
        metadata={"help": "records hold an emitter hit through w also with NEE on (Mueller et al.)"},
    )
    min_gain: float = field(
        default=1.2,
        metadata={"help": "a tree guides while its records say it cuts the variance this much"},
    )
    clamp: float = field(
        default=0.0,
        metadata={
            "help": "records' radiance clamped at this many times the mean of a kernel call's nonzero "
            "records (the trees only; the image stays unbiased; 0: no clamping)"
        },
    )
    spatial_filter: str = field(
        default="nearest",
        metadata={
            "help": "nearest: a record trains its own leaf; stochastic: the leaf at its vertex jittered "
            "within that leaf's box (PPG 2019)"
        },
    )
    directional_filter: str = field(
        default="nearest",
        metadata={
            "help": "nearest: a record's energy goes to its quadtree leaf; box: spread over a square "
            "of that leaf's size around it (PPG 2019)"
        },
    )
    share_loss: str = field(
        default="none",
        metadata={
            "help": "none: share beta where min-gain says the tree pays, else 0; kl / variance: each "
            "tree's share learnt by Adam on that loss from beta up (PPG 2019)"
        },
    )
    decay: float = field(
        default=1.0,
        metadata={
            "help": "share of its energies a tree keeps after each training iteration, the next "
            "iteration's records added to it (1: every iteration's records count alike, as "
            "OpenPGL keeps its statistics; 0: each tree learns from its iteration alone, PPG 2017)"
        },
    )
    seed: int = field(default=0, metadata={"help": "seed of the stochastic spatial filter's jitter"})


@dataclass(frozen=True)
class NeuralOptions:
    """``neural``'s options (``neural.NeuralGuide``): the Q-learning guide's records and
    cells, and an mcnn path net that learns each cell's distribution from them."""

    beta: float = field(
        default=0.5, metadata={"help": "share of directions the guide draws (the rest: cosine sampling)"}
    )
    cell_size: float | None = field(
        default=None, metadata={"help": "hash-grid cell edge, scene units (None: the scene's extent / 8)"}
    )
    rows: int = field(default=8, metadata={"help": "patch rows of each hemisphere"})
    cols: int = field(default=16, metadata={"help": "patch columns of each hemisphere"})
    prior_visits: float = field(
        default=4.0,
        metadata={
            "help": "visits of the net's prediction a patch is shrunk towards (before the net's "
            "first training: of the cell mean)"
        },
    )
    hidden: int = field(default=128, metadata={"help": "neurons of each hidden layer of the path net"})
    layers: int = field(default=2, metadata={"help": "hidden layers of the path net"})
    paths: int = field(
        default=4096, metadata={"help": "Sobol' paths through the net (its edges per layer at most)"}
    )
    frequencies: int = field(default=4, metadata={"help": "sin / cos octaves of the cell position encoding"})
    steps: int = field(default=200, metadata={"help": "Adam steps of the net's first training"})
    warm_steps: int = field(
        default=20, metadata={"help": "Adam steps of each later training (from the last weights)"}
    )
    learning_rate: float = field(default=1e-2, metadata={"help": "Adam's learning rate"})
    seed: int = field(default=0, metadata={"help": "seed of the net's paths and initial weights"})


GUIDE_OPTIONS = {"q-learning": QLearningOptions, "sd-tree": SDTreeOptions, "neural": NeuralOptions}
GUIDES = tuple(GUIDE_OPTIONS)
