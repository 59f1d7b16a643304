"""PathLinear, an nn.Linear over a path-generated edge set (``mcnn.mlp.PathMLP`` stacks them).

PathLinear computes y = x W^T + b with W (out_features, in_features) nonzero only on
its edge set: the parameters (and so the optimizer state) hold nnz weights, never a
dense matrix. Two kernels compute it, chosen by measured speed
(``mcnn bench kernels``, benchmarks/kernels.json):

* ``csr``: W as a CSR matrix (MKL sparse x dense); backward dx = dy W by the CSR of
  W^T, and the weight gradient dW_e = sum_b dy[b, row_e] x[b, col_e] as a sampled
  dense-dense product on the pattern (``torch.sparse.sampled_addmm``). Time and
  memory ~ batch * nnz.
* ``dense``: W scattered into a transient dense matrix, then ``F.linear``. Time
  ~ batch * in * out, faster when the pattern is dense enough that sparse indexing
  costs more than it saves.

``kernel="auto"`` trains with ``csr`` below the measured crossover density of the
layer's size (``auto_kernel``) and ``dense`` above; a forward pass without gradients
picks its kernel per call from the layer's shape, density and the batch size
(``inference_kernel``), so inference is never slower than the dense twin's by more
than the rule's error. Block path layers (whole B x B blocks per edge) are in
``mcnn.blocks``; every layer implements the ``SparseLinear`` interface.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .topology import EdgeSet

# Crossover densities measured by `mcnn bench kernels` (one training step, batch 128,
# 2 cores): CSR beats the dense-masked kernel below ~10 % density at 784x300 (fixed
# per-call costs dominate small layers) and below ~30 % at 4096x4096.
SMALL_LAYER_CROSSOVER = 0.1
LARGE_LAYER_CROSSOVER = 0.25
LARGE_LAYER_WEIGHTS = 1 << 20  # in * out from which a layer counts as large
KERNELS = ("auto", "csr", "dense")
CSR_DTYPES = (torch.float32, torch.float64)  # what torch.sparse.mm runs on the CPU (not fp16 / bf16)
# torch warns on every first CSR construction that the API is in beta; the CSR ops used
# here (sparse.mm, sampled_addmm) are tested against dense references, so say it once here
warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta state")
INITS = ("uniform", "constant")


class _CSRLinearFunction(torch.autograd.Function):
    """y = x W^T with W sparse CSR on a fixed pattern; gradients for x and the nnz values."""

    @staticmethod
    def forward(ctx, x, values, crow, col, crow_t, col_t, perm_t, out_features, in_features):
        W = torch.sparse_csr_tensor(crow, col, values, (out_features, in_features), check_invariants=False)
        ctx.save_for_backward(x, values, crow, col, crow_t, col_t, perm_t)
        ctx.shape = (out_features, in_features)
        return torch.sparse.mm(W, x.t()).t()  # (B, out)

    @staticmethod
    def backward(ctx, grad_y):
        x, values, crow, col, crow_t, col_t, perm_t = ctx.saved_tensors
        out_features, in_features = ctx.shape
        grad_x = grad_values = None
        grad_y = grad_y.contiguous()
        if ctx.needs_input_grad[0]:
            Wt = torch.sparse_csr_tensor(
                crow_t, col_t, values[perm_t], (in_features, out_features), check_invariants=False
            )
            grad_x = torch.sparse.mm(Wt, grad_y.t()).t()  # (B, in)
        if ctx.needs_input_grad[1]:
            pattern = torch.sparse_csr_tensor(
                crow, col, torch.zeros_like(values), (out_features, in_features), check_invariants=False
            )
            grad_values = torch.sparse.sampled_addmm(
                pattern, grad_y.t().contiguous(), x.contiguous(), beta=0.0
            ).values()
        return grad_x, grad_values, None, None, None, None, None, None, None


def exporting() -> bool:
    """Whether the call is being traced for export (``torch.onnx.export``, either exporter,
    ``torch.export`` or ``torch.jit.trace``): layers then compute with standard ops only.

    ``torch.onnx.export`` runs the model under ``torch.jit`` tracing (TorchScript
    exporter) or ``torch.export`` (``dynamo=True``), so these two flags cover it (seen in
    torch 2.13: every forward call during either export had one of them set; both are
    tested in ``tests/test_convert.py``); ``torch.onnx.is_in_onnx_export()`` added 1.6 us
    per layer call (two imports), a tenth of a 300 x 300 layer's batch-1 time."""
    return torch.jit.is_tracing() or torch.compiler.is_exporting()


def auto_kernel(edges: EdgeSet) -> str:
    """The faster training kernel for this pattern, by the measured crossover densities."""
    return training_kernel(edges.in_features, edges.out_features, edges.density)


def training_kernel(in_features: int, out_features: int, density: float) -> str:
    large = in_features * out_features >= LARGE_LAYER_WEIGHTS
    crossover = LARGE_LAYER_CROSSOVER if large else SMALL_LAYER_CROSSOVER
    return "csr" if density < crossover else "dense"


def inference_kernel(in_features: int, out_features: int, density: float, batch: int) -> str:
    """The faster kernel of a forward pass without gradients, by a rule measured here.

    One forward pass, torch 2.13 on 2 cores (``mcnn bench kernels``, inference rows, on
    an AMD EPYC and an Intel Xeon): CSR costs about 0.02-0.04 ms per call before any
    work, so small layers (< 2^20 weights) take the cached dense weight at batch <= 16
    and whenever the layer is narrow (out < 64); above that CSR below 4 % density
    (784 x 300 at 3 %, batch 64: 0.121 against 0.149 ms on the EPYC, 0.172 against 0.161
    on the Xeon) and, from batch 129 on, below 10 % (784 x 300 at 3 %, batch 256: 0.41
    against 0.56 / 0.47 against 0.63 ms), the smaller worst-case loss of the two CPUs'
    crossovers. Large layers take CSR below 15 % density at any batch (4096 x 4096 at
    10 %: 1.0 against 1.2 ms at batch 1, 3.2 against 8.7 ms at batch 64).
    """
    if in_features * out_features < LARGE_LAYER_WEIGHTS:
        if batch <= 16 or out_features < 64:
            return "dense"
        return "csr" if density < 0.04 or (batch > 128 and density < 0.10) else "dense"
    return "csr" if density < 0.15 else "dense"


class SparseLinear(nn.Module):
    """What every mcnn linear layer offers besides ``forward``: y = x W^T + b with W sparse.

    Subclasses store W their own way (an edge set of single weights, or of B x B
    blocks) and implement ``dense_weight`` (differentiable), ``nnz`` and ``edge_set``;
    exporters, sampling and statistics use only this interface.
    """

    in_features: int
    out_features: int
    kernel: str

    def dense_weight(self) -> torch.Tensor:
        """(out, in) dense W, differentiable in the stored values."""
        raise NotImplementedError

    def sparse_weight(self) -> torch.Tensor:
        """(out, in) W as a sparse CSR tensor of the stored weights only (detached): what
        sampling reads, in O(nnz) memory however large out * in is."""
        raise NotImplementedError

    @property
    def nnz(self) -> int:
        """Stored weights (structural nonzeros of W)."""
        raise NotImplementedError

    def edge_set(self) -> EdgeSet:
        """W's pattern as single-weight edges with their path multiplicities."""
        raise NotImplementedError

    @property
    def density(self) -> float:
        return self.nnz / (self.in_features * self.out_features)

    def _cached(self, name: str, build) -> torch.Tensor:
        """``build()``, kept under ``name`` while the layer's own parameters are unchanged
        (for forward passes that record no gradient)."""
        key = [(id(p), p._version) for p in self._parameters.values() if p is not None]
        cached = self.__dict__.get(name)
        if cached is None or cached[0] != key:
            with torch.no_grad():
                cached = (key, build())
            self.__dict__[name] = cached
        return cached[1]

    def _inference_weight(self) -> torch.Tensor:
        """dense_weight(), cached while no gradient is recorded and the parameters are unchanged."""
        return self._cached("_dense_cache", self.dense_weight)

    def _records_gradients(self) -> bool:
        """Whether this call builds a graph (own parameters only: cheap on every call)."""
        return torch.is_grad_enabled() and any(
            p.requires_grad for p in self._parameters.values() if p is not None
        )

    # -- the stored pattern is part of the state ------------------------------------------
    # Tensors with one entry per stored edge (first dimension); they take the saved
    # shape when a state_dict with another pattern is loaded.
    _edge_tensors: tuple[str, ...] = ()

    def _check_saved_pattern(self, state_dict: dict, prefix: str) -> None:
        """Raise ValueError (naming the key and the fix) if the saved pattern cannot fit."""
        raise NotImplementedError

    def _edge_shape(self, name: str) -> tuple:
        """The shape of one edge's entry in the per-edge tensor ``name`` (a scalar here)."""
        return ()

    def _check_edge_tensors(self, state_dict: dict, prefix: str, count: int) -> None:
        """Every saved per-edge tensor (``_edge_tensors``) holds one entry (``_edge_shape``)
        per saved edge, ``count`` of them, with the dtype kind of the layer's own (integer ids
        and levels stay integers, weights stay floats): a mismatch would make the kernels
        read past the buffers."""
        for name in self._edge_tensors:
            saved, own = state_dict.get(prefix + name), getattr(self, name, None)
            if saved is None or own is None:
                continue
            if not torch.is_tensor(saved):
                raise ValueError(f"{name}: a {type(saved).__name__}, expected a tensor")
            if saved.is_floating_point() != own.is_floating_point() or saved.is_complex():
                kind = "a floating-point" if own.is_floating_point() else "an integer"
                raise ValueError(
                    f"{name}: dtype {saved.dtype}, expected {kind} tensor like the layer's {own.dtype}"
                )
            expected = (count, *self._edge_shape(name))
            if tuple(saved.shape) != expected:
                raise ValueError(
                    f"{name}: shape {tuple(saved.shape)}, expected {expected}: one value per saved edge "
                    "(the state dict is damaged or of another layer)"
                )
            if name == "multiplicity" and saved.numel() and int(saved.min()) < 1:
                edge = int(torch.argmin(saved.flatten()))
                raise ValueError(
                    f"multiplicity: {int(saved.min())} at edge {edge}, expected >= 1 (the paths through each "
                    "edge; fan statistics and the init count them): the state dict is damaged"
                )

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing, unexpected, errors):
        """Adopt the saved edges: a layer of the same shapes loads any pattern (another seed,
        another number of paths) by first resizing its per-edge tensors to the saved ones;
        integer buffers also take the saved dtype, so stored levels are never truncated."""
        try:
            self._check_saved_pattern(state_dict, prefix)
        except ValueError as err:
            errors.append(f"{prefix or 'layer '}: {err}")
            return
        for name in self._edge_tensors:
            saved, own = state_dict.get(prefix + name), getattr(self, name)
            if saved is None or own is None:
                continue
            if saved.shape == own.shape and (own.is_floating_point() or saved.dtype == own.dtype):
                continue
            fresh = torch.empty(saved.shape, dtype=own.dtype if own.is_floating_point() else saved.dtype)
            if name in self._parameters:
                self._parameters[name] = nn.Parameter(fresh, requires_grad=own.requires_grad)
            else:
                self._buffers[name] = fresh
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing, unexpected, errors)


def _rebuild_pattern_hook(module, _incompatible_keys) -> None:
    """After ``load_state_dict``: the derived buffers of the loaded pattern (a module-level
    function, so the layer pickles with ``torch.save(model)``)."""
    module._rebuild_pattern()


def _crow(rows: torch.Tensor, num_rows: int) -> torch.Tensor:
    """CSR row pointer of sorted row ids."""
    counts = torch.bincount(rows, minlength=num_rows)
    return torch.cat([torch.zeros(1, dtype=torch.int64), torch.cumsum(counts, 0)])


class EdgeLinear(SparseLinear):
    """y = x W^T + b for W (out, in) nonzero only on a fixed edge set.

    Holds the pattern (rows, cols, CSR row pointers, the permutation to W^T's CSR)
    and the kernel; subclasses say how the nnz edge values are stored by
    implementing ``edge_values()`` (one value per edge, in edge order).
    """

    def __init__(self, in_features: int, out_features: int, edges: EdgeSet | None, kernel: str = "auto"):
        super().__init__()
        if edges is None:
            edges = EdgeSet.dense(in_features, out_features)
        if (edges.in_features, edges.out_features) != (in_features, out_features):
            raise ValueError(
                f"edge set is for a ({edges.out_features}, {edges.in_features}) weight, "
                f"but a ({in_features} -> {out_features}) layer needs ({out_features}, {in_features})"
            )
        if kernel not in KERNELS:
            raise ValueError(f"kernel={kernel!r}: expected one of {', '.join(KERNELS)}")
        if edges.nnz >= 2**31:
            raise ValueError(f"{edges.nnz} edges: a layer holds at most 2^31 - 1 (int32 indices)")
        self.in_features, self.out_features = in_features, out_features
        self.auto = kernel == "auto"  # training by auto_kernel, inference by inference_kernel
        self.kernel = kernel if kernel != "auto" else auto_kernel(edges)
        # Saved state: the CSR pattern of W in int32 (8 bytes per edge with its value
        # excluded); the rest is derived and rebuilt after load_state_dict.
        self.register_buffer("crow", _crow(edges.rows, out_features).int())
        self.register_buffer("cols", edges.cols.int())
        self._rebuild_pattern()
        self.register_load_state_dict_post_hook(_rebuild_pattern_hook)
        self.bias = None

    _edge_tensors = ("cols",)

    def _check_saved_pattern(self, state_dict: dict, prefix: str) -> None:
        crow, cols = state_dict.get(prefix + "crow"), state_dict.get(prefix + "cols")
        if crow is None or cols is None:
            return  # torch reports the missing keys
        if crow.ndim != 1 or crow.numel() != self.out_features + 1:
            raise ValueError(
                f"the saved pattern has {crow.numel() - 1} output rows (crow {tuple(crow.shape)}), this "
                f"{type(self).__name__} has out_features={self.out_features}: build it with the saved widths"
            )
        for name, ids in (("crow", crow), ("cols", cols)):
            if (
                not torch.is_tensor(ids)
                or ids.is_floating_point()
                or ids.is_complex()
                or ids.dtype == torch.bool
            ):
                raise ValueError(
                    f"{name}: dtype {getattr(ids, 'dtype', type(ids).__name__)}, expected an integer tensor"
                )
        if cols.ndim != 1:
            raise ValueError(f"cols: shape {tuple(cols.shape)}, expected one column id per saved edge (1-D)")
        crow, cols = crow.long(), cols.long()
        counts = crow[1:] - crow[:-1]
        if int(crow[0]) != 0 or bool((counts < 0).any()) or int(crow[-1]) != cols.numel():
            raise ValueError(f"crow is not a CSR row pointer of {cols.numel()} saved columns")
        if cols.numel() and int(cols.min()) < 0:
            raise ValueError(f"cols: holds the negative column {int(cols.min())}; column ids are >= 0")
        if cols.numel() and int(cols.max()) >= self.in_features:
            raise ValueError(
                f"the saved pattern has columns up to {int(cols.max())}, this {type(self).__name__} has "
                f"in_features={self.in_features}: build it with the saved widths"
            )
        rows = torch.repeat_interleave(torch.arange(self.out_features), counts)
        if cols.numel() > 1 and bool(((rows * self.in_features + cols).diff() <= 0).any()):
            raise ValueError("the saved columns are not sorted and unique within each row (CSR order)")
        self._check_edge_tensors(state_dict, prefix, cols.numel())

    def _rebuild_pattern(self) -> None:
        """Row ids and the CSR of W^T (as a permutation of the edges) from crow/cols."""
        counts = self.crow[1:].long() - self.crow[:-1].long()
        rows = torch.repeat_interleave(torch.arange(self.out_features), counts)
        perm_t = torch.argsort(self.cols.long() * self.out_features + rows)
        self.register_buffer("rows", rows, persistent=False)  # (nnz,) int64
        self.register_buffer("perm_t", perm_t, persistent=False)
        self.register_buffer(
            "crow_t", _crow(self.cols.long()[perm_t], self.in_features).int(), persistent=False
        )
        self.register_buffer("col_t", rows[perm_t].int(), persistent=False)
        self._density = rows.numel() / (self.in_features * self.out_features)
        if self.auto:  # a loaded pattern may have another density
            self.kernel = training_kernel(self.in_features, self.out_features, self._density)

    def edge_values(self) -> torch.Tensor:
        """(nnz,) the weights W[rows[e], cols[e]]."""
        raise NotImplementedError

    @property
    def nnz(self) -> int:
        return int(self.rows.numel())

    def sparse_weight(self) -> torch.Tensor:
        values = self.edge_values().detach()
        size = (self.out_features, self.in_features)
        return torch.sparse_csr_tensor(
            self.crow.long(), self.cols.long(), values, size, check_invariants=False
        )

    def edge_multiplicity(self) -> torch.Tensor:
        """(nnz,) paths through each edge (ones where the layer has no path counts)."""
        return torch.ones(self.nnz, dtype=torch.int64)

    def edge_set(self) -> EdgeSet:
        return EdgeSet(
            self.in_features, self.out_features, self.rows, self.cols.long(), self.edge_multiplicity()
        )

    def fan_in(self) -> torch.Tensor:
        return torch.bincount(self.rows, minlength=self.out_features)

    def dense_weight(self) -> torch.Tensor:
        """(out, in) dense W, differentiable in the edge values. A complete pattern (every
        weight stored) is W itself in CSR order, so it is a view, with no scatter and no
        gather in the backward pass (a walk's narrow last layer is usually complete)."""
        values = self.edge_values()
        if values.numel() == self.out_features * self.in_features:
            W = values.view(self.out_features, self.in_features)
            return W if torch.is_grad_enabled() else W.clone()  # callers may write into it
        W = values.new_zeros(self.out_features, self.in_features)
        return W.index_put((self.rows, self.cols), values)

    def _export_weight(self) -> torch.Tensor:
        """W as an exported graph computes it: the nnz values scattered (ScatterElements) at
        flat indices into a broadcast zero, so the file holds the values and their indices,
        never the dense matrix (ORT folds the scatter into one constant at session start)."""
        flat = self.rows * self.in_features + self.cols.long()
        values = self.edge_values()
        zero = values.new_zeros(1).expand(self.out_features * self.in_features)
        return zero.scatter(0, flat, values).view(self.out_features, self.in_features)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if exporting():
            return F.linear(x, self._export_weight(), self.bias)
        if x.shape[-1] != self.in_features:
            raise ValueError(
                f"input has {x.shape[-1]} features in its last dimension (shape {tuple(x.shape)}), "
                f"{type(self).__name__} expects {self.in_features}"
            )
        training = self._records_gradients()
        kernel = self.kernel
        if self.auto and not training:  # per call, by the measured rule (cheap: a few comparisons)
            batch = x.numel() // self.in_features
            kernel = inference_kernel(self.in_features, self.out_features, self._density, batch)
        if kernel == "csr" and x.dtype not in CSR_DTYPES:  # MKL's sparse kernels: float32 / float64 only
            kernel = "dense"
        if kernel == "dense" or x.numel() == 0:
            W = self.dense_weight() if training else self._inference_weight()
            return F.linear(x, W, self.bias)  # any leading dimensions
        lead = x.shape[:-1]
        x2 = x.reshape(-1, self.in_features)  # (B, in)
        y = _CSRLinearFunction.apply(
            x2,
            self.edge_values(),
            self.crow,
            self.cols,
            self.crow_t,
            self.col_t,
            self.perm_t,
            self.out_features,
            self.in_features,
        )
        if self.bias is not None:
            y = y + self.bias
        return y.reshape(*lead, self.out_features)

    def extra_repr(self) -> str:
        return (
            f"in_features={self.in_features}, out_features={self.out_features}, "
            f"nnz={self.nnz}, density={self.density:.4f}, kernel={self.kernel}, "
            f"bias={self.bias is not None}"
        )


class PathLinear(EdgeLinear):
    """A drop-in for nn.Linear whose weight exists only on an edge set.

    Args:
        in_features, out_features: as nn.Linear.
        edges: the EdgeSet (pattern) of W; ``None`` means fully connected.
        bias: learn an additive bias, as nn.Linear.
        kernel: ``"auto"``, ``"csr"`` or ``"dense"`` (see the module docstring).
        init: ``"uniform"``: w ~ U(-1/sqrt(f_j), 1/sqrt(f_j)) with f_j the actual
            fan-in of output neuron j (nn.Linear's rule, per neuron); ``"constant"``:
            the deterministic |w| = 1/sqrt(f_j) of Keller & Van keirsbilck (MCQMC 2020)
            with signs alternating over a neuron's edges.
        generator: torch.Generator for the initialisation (determinism per seed).
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        edges: EdgeSet | None = None,
        bias: bool = True,
        kernel: str = "auto",
        init: str = "uniform",
        generator: torch.Generator | None = None,
        dtype=None,
    ):
        if edges is None:  # fully connected, as nn.Linear
            edges = EdgeSet.dense(in_features, out_features)
        super().__init__(in_features, out_features, edges, kernel)
        if init not in INITS:
            raise ValueError(f"init={init!r}: expected one of {', '.join(INITS)}")
        self.init = init
        self.register_buffer("multiplicity", edges.multiplicity.int())
        dtype = dtype or torch.get_default_dtype()
        self.weight = nn.Parameter(torch.empty(self.nnz, dtype=dtype))  # (nnz,)
        self.bias = nn.Parameter(torch.empty(out_features, dtype=dtype)) if bias else None
        self.reset_parameters(generator)

    _edge_tensors = ("cols", "multiplicity", "weight")

    def edge_values(self) -> torch.Tensor:
        return self.weight

    def edge_multiplicity(self) -> torch.Tensor:
        return self.multiplicity.long()

    @classmethod
    def from_dense(
        cls, weight: torch.Tensor, bias: torch.Tensor | None = None, kernel: str = "auto"
    ) -> PathLinear:
        """A PathLinear over the nonzeros of a dense (out, in) weight, values copied."""
        rows, cols = torch.nonzero(weight, as_tuple=True)
        edges = EdgeSet(weight.shape[1], weight.shape[0], rows, cols, torch.ones_like(rows))
        layer = cls(weight.shape[1], weight.shape[0], edges, bias=bias is not None, kernel=kernel)
        with torch.no_grad():
            layer.weight.copy_(weight[rows, cols])
            if bias is not None:
                layer.bias.copy_(bias)
        return layer

    @torch.no_grad()
    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        fan_in = self.fan_in().clamp(min=1).to(self.weight.dtype)
        bound = 1.0 / fan_in.sqrt()  # (out,)
        if self.init == "uniform":
            uniform_init_(self.weight, bound[self.rows], generator)
        else:
            position = torch.arange(self.nnz) - self.crow.long()[self.rows]  # index within its row
            sign = 1.0 - 2.0 * (position % 2).to(self.weight.dtype)
            self.weight.copy_(sign * bound[self.rows])
        if self.bias is not None:
            uniform_init_(self.bias, bound, generator)


def dense_weight_of(layer: nn.Module) -> np.ndarray:
    """The (out, in) float32 weight of an nn.Linear or EdgeLinear, as numpy (for exporters)."""
    w = layer.dense_weight() if isinstance(layer, SparseLinear) else layer.weight
    return w.detach().float().numpy()


def layer_nnz(layer: nn.Module) -> int:
    """Number of stored weights of a linear layer (bias not counted)."""
    if isinstance(layer, SparseLinear):
        return layer.nnz
    return int(layer.weight.numel())


@torch.no_grad()
def uniform_init_(tensor: torch.Tensor, bound, generator: torch.Generator | None = None) -> torch.Tensor:
    """tensor <- U(-bound, bound), ``bound`` broadcast against it, drawn from ``generator``.

    With bound = 1 / sqrt(fan_in) this is nn.Linear's and nn.Conv2d's default
    initialisation (He et al. 2015's kaiming_uniform with a = sqrt(5)), made seedable.
    """
    u = torch.rand(tensor.shape, generator=generator, dtype=tensor.dtype)
    return tensor.copy_((2 * u - 1) * bound)
