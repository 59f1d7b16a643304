"""The sparse-training libraries a user would pick instead of mcnn, as benchmark rows.

* SparseLab (``pip install sparselab``): ``sparselab.SparseLinear`` stores each weight
  matrix as Padded-CSR and runs its own CPU kernels; topology algorithms ``Static``
  (a fixed random mask), ``SET`` (Mocanu et al. 2018: drop the smallest weights, regrow
  at random) and ``RigL`` (Evci et al. 2020: regrow where the dense gradient is
  largest), each stepped after ``optimizer.step()``.
* rigl-torch (``pip install rigl-torch``): RigL on dense ``nn.Linear`` weights with
  masks; its ``RigLScheduler`` is called between ``backward()`` and ``optimizer.step()``
  and skips the optimizer on the steps it changes the topology (its README's loop).

A peer row gets the *per-layer* weight count of the mcnn row it stands beside, so both
hold the same nnz in every layer (SparseLab's padding slots are not counted as
weights: ``SparseLinear.nnz`` counts live connections). Both peers draw their masks
from torch's global generator, seeded here from the row's seed; the algorithms' own
settings are the libraries' defaults, as a user would take them (SparseLab:
drop_fraction 0.3, update every 100 steps; rigl-torch: delta 100, alpha 0.3, topology
updates until 75 % of the steps, its README's T_end). One departure: rigl-torch's
"uniform" distribution keeps the first layer dense (the RigL paper's ImageNet
convention), which cannot reach 10 % of a 784/300/300/10 net's weights (its first layer
holds 72 % of them), so every layer here is given its own density, as SparseLab's are.

rigl-torch imports torchvision at import time only to recognise ResNet blocks
(``rigl_torch.util.get_weighted_layers``); PyPI's torchvision wheels are CUDA builds
that do not load beside the CPU torch this project pins. When torchvision is missing,
``rigl_torch`` is imported with a torchvision of two empty ResNet block classes (which no
MLP layer is an instance of), removed from ``sys.modules`` again right after.
"""

from __future__ import annotations

import importlib
import sys
import types
import warnings
from collections.abc import Callable, Sequence

import torch
from torch import nn

from ..mlp import MLP
from ..qmc import SALT_PEER_MASK, derive_seed

# peer row name -> (package, algorithm)
PEERS = {
    "sparselab-static": ("sparselab", "Static"),
    "sparselab-set": ("sparselab", "SET"),
    "sparselab-rigl": ("sparselab", "RigL"),
    "rigl-torch": ("rigl", "RigLScheduler"),
}
PACKAGES = {"sparselab": "sparselab", "rigl": "rigl_torch"}  # --peers name -> module
RIGL_TORCH_T_END = 0.75  # rigl-torch README: topology updates stop at 75 % of the steps
# SparseLab's RigL hooks every layer's backward, the first one's input needs no gradient, and
# torch warns on each such call that the hook sees the outputs' gradients (what RigL reads)
warnings.filterwarnings("ignore", message="Full backward hook is firing")


def import_peer(package: str):
    """The peer's module, or ImportError with the line to print (how to install it)."""
    if package not in PACKAGES:
        raise ValueError(f"peer {package!r}: expected one of {', '.join(PACKAGES)}")
    module = PACKAGES[package]
    try:
        if package == "rigl":
            return _import_rigl_torch(module)
        return importlib.import_module(module)
    except ImportError as error:
        raise ImportError(
            f"peer {package} skipped: {module} is not importable ({error}); pip install -e '.[peers]'"
        ) from error


def _import_rigl_torch(module: str):
    try:
        importlib.import_module("torchvision")
        return importlib.import_module(f"{module}.RigL")
    except (ImportError, RuntimeError, OSError):  # missing, or a CUDA build that cannot load here
        sys.modules.pop("torchvision", None)
    saved = {name: sys.modules.get(name) for name in ("torchvision", "torchvision.models")}
    shim = types.ModuleType("torchvision")
    shim.models = types.ModuleType("torchvision.models")
    shim.models.resnet = types.SimpleNamespace(
        Bottleneck=type("Bottleneck", (), {}), BasicBlock=type("BasicBlock", (), {})
    )
    sys.modules.update({"torchvision": shim, "torchvision.models": shim.models})
    try:
        return importlib.import_module(f"{module}.RigL")
    finally:
        for name, module in saved.items():
            if module is None:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = module


def available_peers(packages: Sequence[str]) -> tuple[list[str], list[str]]:
    """(peer row names whose package imports, one line per package that does not)."""
    rows, skipped = [], []
    for package in packages:
        try:
            import_peer(package)
        except ImportError as error:
            skipped.append(str(error))
            continue
        rows += [name for name, (p, _) in PEERS.items() if p == package]
    return rows, skipped


class PeerMLP(MLP):
    """Normalize, then a peer's sparse layers with ReLU between them (mcnn's MLP container),
    each layer holding ``layer_nnz[l]`` weights (SparseLab: in expectation, its masks
    are Bernoulli; rigl-torch: exactly).

    ``sparse_step(optimizer, total_steps)`` gives the callable that replaces
    ``optimizer.step()`` in the training loop (it also steps the peer's algorithm)."""

    def __init__(self, peer: str, sizes: Sequence[int], layer_nnz: Sequence[int], seed: int = 0,
                 input_mean: float = 0.0, input_std: float = 1.0):  # fmt: skip
        if peer not in PEERS:
            raise ValueError(f"peer {peer!r}: expected one of {', '.join(PEERS)}")
        sizes = tuple(int(s) for s in sizes)
        dense = [a * b for a, b in zip(sizes[:-1], sizes[1:])]
        if len(layer_nnz) != len(dense) or not all(0 < k <= d for k, d in zip(layer_nnz, dense)):
            raise ValueError(
                f"layer_nnz={list(layer_nnz)}: expected one count in [1, in x out] per layer of {sizes}"
            )
        package, algorithm = PEERS[peer]
        self.peer, self._module = peer, import_peer(package)
        self.mask_seed = derive_seed(seed, SALT_PEER_MASK)
        self.densities = [k / d for k, d in zip(layer_nnz, dense)]
        torch.manual_seed(self.mask_seed)  # both libraries draw masks and values from it
        if package == "sparselab":
            layers = [
                self._module.SparseLinear(a, b, sparsity=1.0 - density)
                for (a, b), density in zip(zip(sizes[:-1], sizes[1:]), self.densities)
            ]
        else:
            layers = [nn.Linear(a, b) for a, b in zip(sizes[:-1], sizes[1:])]
        super().__init__(sizes, layers, input_mean, input_std)
        self.algorithm = None
        if package == "sparselab":
            algo = getattr(self._module, algorithm)
            sparsity = 1.0 - sum(layer_nnz) / sum(dense)  # recorded by the algorithm, not used to mutate
            self.algorithm = algo(sparsity) if algorithm == "Static" else algo(sparsity, seed=self.mask_seed)
            self.apply(self.algorithm)

    def layer_live_weights(self) -> list[int]:
        """Live connections per layer (SparseLab: without padding; rigl-torch: its masks)."""
        if self.peer == "rigl-torch":
            masks = self.algorithm.backward_masks if self.algorithm is not None else [None] * len(self.layers)
            return [int(m.sum()) if m is not None else l.weight.numel() for m, l in zip(masks, self.layers)]
        return [int(layer.nnz) for layer in self.layers]

    @property
    def nnz(self) -> int:
        return sum(self.layer_live_weights())

    def sparse_step(self, optimizer: torch.optim.Optimizer, total_steps: int) -> Callable[[], None]:
        """The training loop's replacement of ``optimizer.step()`` for this peer."""
        if self.peer != "rigl-torch":
            algorithm = self.algorithm

            def step():
                optimizer.step()
                algorithm.step()

            return step
        torch.manual_seed(self.mask_seed)
        scheduler_class = self._module.RigLScheduler
        densities = self.densities

        class EveryLayerRigL(scheduler_class):
            """rigl-torch's scheduler with a density per layer (its 'uniform' keeps layer 0 dense)."""

            def random_sparsify(self):
                self.S = [1.0 - d for d in densities]
                super().random_sparsify()
                for l, (w, mask) in enumerate(zip(self.W, self.backward_masks)):  # what it drew
                    self.S[l] = 0.0 if mask is None else 1.0 - float(mask.sum()) / w.numel()

        optimizer_step = optimizer.step  # the lr scheduler's tracked step, which rigl-torch replaces:
        self.algorithm = EveryLayerRigL(
            self, optimizer, dense_allocation=sum(densities) / len(densities),
            T_end=max(int(RIGL_TORCH_T_END * total_steps), 1), ignore_linear_layers=False,
        )  # fmt: skip
        optimizer.step = optimizer_step  # its wrapper's two calls are made in step() below
        scheduler = self.algorithm

        def step():
            if scheduler():  # False on the steps it rewires (the optimizer step is skipped)
                optimizer.step()
                scheduler.reset_momentum()
                scheduler.apply_mask_to_weights()

        return step


def peer_model(peer: str, sizes, layer_nnz, seed: int, input_mean: float, input_std: float) -> PeerMLP:
    """A ``PeerMLP`` at ``layer_nnz`` weights per layer (the mcnn row's)."""
    return PeerMLP(peer, sizes, layer_nnz, seed, input_mean, input_std)


def sparselab_sparsify(model: nn.Module, layer_nnz: dict[str, int], algorithm: str = "Static", seed: int = 0):
    """(a copy of ``model`` whose named ``nn.Linear`` layers are ``sparselab.SparseLinear`` at
    ``layer_nnz[name]`` weights each, the SparseLab algorithm governing them) for any model
    (a transformer's projections): the peer of ``mcnn.sparsify``. Call ``algorithm.step()``
    after every ``optimizer.step()``."""
    import copy

    sparselab = import_peer("sparselab")
    if algorithm not in ("Static", "SET", "RigL"):
        raise ValueError(f"algorithm={algorithm!r}: expected Static, SET or RigL")
    sparse = copy.deepcopy(model)
    mask_seed = derive_seed(seed, SALT_PEER_MASK)
    torch.manual_seed(mask_seed)
    total = dense = 0
    for name, nnz in layer_nnz.items():
        linear = sparse.get_submodule(name)
        size = linear.in_features * linear.out_features
        if not isinstance(linear, nn.Linear) or not 0 < nnz <= size:
            raise ValueError(f"layer {name!r}: expected an nn.Linear and 1 <= nnz <= {size}, got nnz={nnz}")
        layer = sparselab.SparseLinear(
            linear.in_features, linear.out_features, bias=linear.bias is not None, sparsity=1.0 - nnz / size
        )
        parent, _, child = name.rpartition(".")
        setattr(sparse.get_submodule(parent) if parent else sparse, child, layer)
        total, dense = total + nnz, dense + size
    kind = getattr(sparselab, algorithm)
    algo = kind(1.0 - total / dense) if algorithm == "Static" else kind(1.0 - total / dense, seed=mask_seed)
    sparse.apply(algo)
    return sparse, algo
