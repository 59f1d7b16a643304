"""Block path layers: paths over blocks of B neurons, each path edge a dense B x B block.

A layer n -> m with block size B has nb_in = ceil(n / B) input and nb_out = ceil(m / B)
output blocks; paths drawn through the block widths (``mcnn.paths``, any walk) give
its block edges (J, I), each a dense B x B weight block W_JI, so

    y_J = sum_{I in in(J)} W_JI x_I + b_J          (x_I: the I-th slice of B inputs).

Widths that are not multiples of B get a last, partial block: its missing rows and
columns are structurally zero (never counted in ``nnz``, never nonzero in
``dense_weight``). Coverage carries over from the block walk: every block is on a
path, so every neuron is; for Sobol' walks over power-of-two block counts every
output block receives exactly P / nb_out paths.

Kernel (``block``): activations feature-major, x^T (nb_in B, batch) viewed as
(nb_in, B, batch), so gathering an input block copies contiguous rows. Out block J's
in-blocks are padded to the largest fan-in F (index 0, zero weights), and

    y_J = [W_J1 ... W_JF] @ [x_I1; ...; x_IF]      (B, F B) @ (F B, batch)

is one gather of (nb_out, F) input blocks and one batched matmul: time and memory
~ batch * nb_out * F * B^2, i.e. ~ batch * nnz. ``MLP`` keeps activations
feature-major across consecutive block layers. The same graph is the ``block``
format of ``mcnn.export`` (Gather + MatMul in ONNX Runtime).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .layers import LARGE_LAYER_WEIGHTS, SparseLinear, exporting, uniform_init_
from .topology import EdgeSet

BLOCK_KERNELS = ("auto", "block", "dense")


class _BlockMatmul(torch.autograd.Function):
    """y_J = Wp_J @ [x_I1; ...; x_IF] for all out blocks J at once, with its backward.

    xb (nb, B, batch) input blocks (plus the zero block when padded), Wp (nb_out, B, F B),
    table (nb_out F,) in-block ids. Backward: dWp = dy g^T (one bmm), and the input
    gradient dg = Wp^T dy (one bmm) added back into the blocks it was gathered from by
    one index_add_ over contiguous rows.
    """

    @staticmethod
    def forward(ctx, xb, Wp, table, nb_in):
        nb_out, b, fb = Wp.shape
        batch = xb.shape[2]
        g = xb.index_select(0, table).reshape(nb_out, fb, batch)  # (nb_out, F B, batch)
        ctx.save_for_backward(g, Wp, table)
        ctx.nb = xb.shape[0]
        return torch.bmm(Wp, g)  # (nb_out, B, batch)

    @staticmethod
    def backward(ctx, dy):
        g, Wp, table = ctx.saved_tensors
        dy = dy.contiguous()
        d_xb = d_Wp = None
        if ctx.needs_input_grad[1]:
            d_Wp = torch.bmm(dy, g.transpose(1, 2))
        if ctx.needs_input_grad[0]:
            b, batch = Wp.shape[1], dy.shape[2]
            dg = torch.bmm(Wp.transpose(1, 2), dy).reshape(-1, b, batch)  # (nb_out F, B, batch)
            d_xb = dy.new_zeros(ctx.nb, b, batch).index_add_(0, table, dg)
        return d_xb, d_Wp, None, None


def _rebuild_table_hook(module, _incompatible_keys) -> None:
    """After ``load_state_dict``: the gather table of the loaded blocks (module-level, so
    the layer pickles)."""
    module._rebuild_table()


def num_blocks(width: int, block: int) -> int:
    return -(-int(width) // int(block))


def block_widths(sizes, block: int) -> tuple[int, ...]:
    """Widths in blocks, ceil(n_l / B), of a network of widths ``sizes``."""
    if isinstance(block, bool) or int(block) != block or block < 1:
        raise ValueError(f"block={block!r}: expected a block size >= 1 (neurons per block)")
    return tuple(num_blocks(n, block) for n in sizes)


class BlockPathLinear(SparseLinear):
    """An nn.Linear drop-in whose weight is a set of dense B x B blocks on block edges.

    Args:
        in_features, out_features: as nn.Linear.
        block: B, neurons per block.
        block_edges: EdgeSet over (nb_in, nb_out) blocks (``edges_from_paths`` of paths
            drawn through the block widths); its multiplicity is kept.
        bias: learn an additive bias.
        kernel: ``"block"`` (gather + batched matmul), ``"dense"`` (the dense W), or
            ``"auto"``: ``block`` except for forward passes without gradients of small
            layers at batch <= 16, which use a cached dense W.
        generator: for the initialisation U(-1/sqrt(f_j), 1/sqrt(f_j)), f_j the actual
            fan-in of output neuron j.
    """

    feature_major = True  # MLP may chain forward_feature_major across these layers
    _edge_tensors = ("block_rows", "block_cols", "multiplicity", "weight")

    def __init__(
        self,
        in_features: int,
        out_features: int,
        block: int,
        block_edges: EdgeSet,
        bias: bool = True,
        kernel: str = "auto",
        generator: torch.Generator | None = None,
        dtype=None,
    ):
        super().__init__()
        nb_in, nb_out = num_blocks(in_features, block), num_blocks(out_features, block)
        if (block_edges.in_features, block_edges.out_features) != (nb_in, nb_out):
            raise ValueError(
                f"block edge set is for ({block_edges.out_features}, {block_edges.in_features}) blocks, "
                f"but {in_features} -> {out_features} with block {block} needs ({nb_out}, {nb_in})"
            )
        if kernel not in BLOCK_KERNELS:
            raise ValueError(f"kernel={kernel!r}: expected one of {', '.join(BLOCK_KERNELS)}")
        self.in_features, self.out_features, self.block = int(in_features), int(out_features), int(block)
        self.nb_in, self.nb_out = nb_in, nb_out
        self.auto = kernel == "auto"
        self.kernel = "block" if kernel == "auto" else kernel
        order = torch.argsort(block_edges.rows * nb_in + block_edges.cols)  # CSR order of blocks
        self.register_buffer("block_rows", block_edges.rows[order].int())
        self.register_buffer("block_cols", block_edges.cols[order].int())
        self.register_buffer("multiplicity", block_edges.multiplicity[order].int())
        self._rebuild_table()
        self.register_load_state_dict_post_hook(_rebuild_table_hook)
        dtype = dtype or torch.get_default_dtype()
        e, b = self.block_rows.numel(), self.block
        self.weight = nn.Parameter(torch.empty(e, b, b, dtype=dtype))  # (E, B, B): W_JI[r, c]
        self.bias = nn.Parameter(torch.empty(out_features, dtype=dtype)) if bias else None
        self.reset_parameters(generator)

    def _rebuild_table(self) -> None:
        """Each edge's slot in its out block, and the (nb_out, F) table of in-blocks; slots
        past an out block's fan-in point at block nb_in, an all-zero block appended to the
        input (so padding contributes nothing, and gets no gradient)."""
        rows, cols = self.block_rows.long(), self.block_cols.long()
        fan = torch.bincount(rows, minlength=self.nb_out)
        start = torch.cumsum(fan, 0) - fan
        slot = torch.arange(rows.numel()) - start[rows]
        width = max(int(fan.max()) if fan.numel() else 0, 1)
        table = torch.full((self.nb_out, width), self.nb_in, dtype=torch.int64)
        table[rows, slot] = cols
        self.padded = bool((table == self.nb_in).any())
        self.register_buffer("slot", slot, persistent=False)  # (E,)
        self.register_buffer("table", table.flatten(), persistent=False)  # (nb_out F,)
        self.fan_width = width

    def _edge_shape(self, name: str) -> tuple:
        return (self.block, self.block) if name == "weight" else ()

    def _check_saved_pattern(self, state_dict: dict, prefix: str) -> None:
        rows, cols = state_dict.get(prefix + "block_rows"), state_dict.get(prefix + "block_cols")
        weight = state_dict.get(prefix + "weight")
        if rows is None or cols is None or weight is None:
            return  # torch reports the missing keys
        if weight.ndim != 3 or tuple(weight.shape[1:]) != (self.block, self.block):
            raise ValueError(
                f"the saved weight {tuple(weight.shape)} holds {tuple(weight.shape[1:])} blocks, this layer "
                f"has block={self.block}: build it with the saved block size"
            )
        if not rows.shape == cols.shape == weight.shape[:1]:
            raise ValueError("block_rows, block_cols and weight disagree on the number of block edges")
        self._check_edge_tensors(state_dict, prefix, rows.shape[0])
        rows, cols = rows.long(), cols.long()
        for name, ids, limit, width in (("rows", rows, self.nb_out, "out"), ("cols", cols, self.nb_in, "in")):
            if ids.numel() and int(ids.min()) < 0:
                raise ValueError(
                    f"block_{name}: holds the negative block {int(ids.min())}; block ids are >= 0"
                )
            if ids.numel() and int(ids.max()) >= limit:
                raise ValueError(
                    f"the saved block_{name} reach block {int(ids.max())}, this layer has {limit} "
                    f"{width} blocks of {self.block}: build it with the saved widths"
                )
        if rows.numel() > 1 and bool(((rows * self.nb_in + cols).diff() <= 0).any()):
            raise ValueError("the saved block edges are not sorted and unique (CSR order of blocks)")

    # -- the SparseLinear interface -------------------------------------------------
    def _valid(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(E, B) masks of the rows and columns of each block inside the true widths."""
        r = torch.arange(self.block)
        rows_ok = (self.block_rows.long()[:, None] * self.block + r) < self.out_features
        cols_ok = (self.block_cols.long()[:, None] * self.block + r) < self.in_features
        return rows_ok, cols_ok

    @property
    def nnz(self) -> int:
        rows_ok, cols_ok = self._valid()
        return int((rows_ok.sum(1) * cols_ok.sum(1)).sum())

    @property
    def num_block_edges(self) -> int:
        return int(self.block_rows.numel())

    def dense_weight(self) -> torch.Tensor:
        b = self.block
        W = self.weight.new_zeros(self.nb_out, self.nb_in, b, b)
        W = W.index_put((self.block_rows.long(), self.block_cols.long()), self.weight)
        W = W.permute(0, 2, 1, 3).reshape(self.nb_out * b, self.nb_in * b)
        return W[: self.out_features, : self.in_features]

    def sparse_weight(self) -> torch.Tensor:
        """The stored block entries inside the layer's widths as a CSR tensor, never dense
        (entry (i, j) of block e is W[block_rows[e] B + i, block_cols[e] B + j])."""
        b, r = self.block, torch.arange(self.block)
        rows = (self.block_rows.long()[:, None, None] * b + r[None, :, None]).expand(-1, b, b)
        cols = (self.block_cols.long()[:, None, None] * b + r[None, None, :]).expand(-1, b, b)
        keep = (rows < self.out_features) & (cols < self.in_features)
        size = (self.out_features, self.in_features)
        coo = torch.sparse_coo_tensor(torch.stack([rows[keep], cols[keep]]), self.weight.detach()[keep], size)
        return coo.coalesce().to_sparse_csr()

    def edge_set(self) -> EdgeSet:
        b, r = self.block, torch.arange(self.block)
        rows = (self.block_rows.long()[:, None, None] * b + r[None, :, None]).expand(-1, b, b)
        cols = (self.block_cols.long()[:, None, None] * b + r[None, None, :]).expand(-1, b, b)
        mult = self.multiplicity.long()[:, None, None].expand(-1, b, b)
        keep = (rows < self.out_features) & (cols < self.in_features)
        return EdgeSet(self.in_features, self.out_features, rows[keep], cols[keep], mult[keep])

    def fan_in(self) -> torch.Tensor:
        """(out,) weights per output neuron."""
        cols_ok = self._valid()[1].sum(1)  # (E,) valid columns of each block
        per_block_row = torch.zeros(self.nb_out, dtype=torch.int64).index_add_(
            0, self.block_rows.long(), cols_ok
        )
        return per_block_row.repeat_interleave(self.block)[: self.out_features]

    @torch.no_grad()
    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        bound = 1.0 / self.fan_in().clamp(min=1).to(self.weight.dtype).sqrt()  # (out,)
        bound = F.pad(bound, (0, self.nb_out * self.block - self.out_features))
        rows = self.block_rows.long()[:, None] * self.block + torch.arange(self.block)  # (E, B)
        uniform_init_(self.weight, bound[rows][:, :, None], generator)
        rows_ok, cols_ok = self._valid()
        self.weight.mul_((rows_ok[:, :, None] & cols_ok[:, None, :]).to(self.weight.dtype))
        if self.bias is not None:
            uniform_init_(self.bias, bound[: self.out_features], generator)

    # -- compute -----------------------------------------------------------------------
    def padded_weight(self) -> torch.Tensor:
        """(nb_out, B, F B): out block J's row of blocks [W_J1 ... W_JF], zero-padded."""
        b, width = self.block, self.fan_width
        W = self.weight.new_zeros(self.nb_out, width, b, b)
        W = W.index_put((self.block_rows.long(), self.slot), self.weight)
        return W.permute(0, 2, 1, 3).reshape(self.nb_out, b, width * b)

    def _weights_for_call(self) -> torch.Tensor:
        if self._records_gradients():
            return self.padded_weight()
        return self._cached("_padded_cache", self.padded_weight)

    def forward_feature_major(self, xt: torch.Tensor) -> torch.Tensor:
        """(nb_in B, batch) feature-major input -> (nb_out B, batch); rows past the true
        widths are zero in and zero out (their weights and bias are zero)."""
        b, batch = self.block, xt.shape[1]
        xb = xt.reshape(self.nb_in, b, batch)
        if self.padded:
            xb = torch.cat([xb, xb.new_zeros(1, b, batch)])
        y = _BlockMatmul.apply(xb, self._weights_for_call(), self.table, self.nb_in)  # (nb_out, B, batch)
        y = y.reshape(self.nb_out * b, batch)
        if self.bias is not None:
            y = y + F.pad(self.bias, (0, self.nb_out * b - self.out_features))[:, None]
        return y

    def to_feature_major(self, x2: torch.Tensor) -> torch.Tensor:
        """(batch, in) -> (nb_in B, batch), zero-padded."""
        return F.pad(x2, (0, self.nb_in * self.block - self.in_features)).t()

    def from_feature_major(self, yt: torch.Tensor) -> torch.Tensor:
        """(nb_out B, batch) -> (batch, out)."""
        return yt[: self.out_features].t()

    def call_kernel(self, batch: int) -> str:
        """The kernel of this call: ``auto`` takes the cached dense W for forward passes
        without gradients of small layers at batch <= 16 (where per-call costs dominate);
        an exported graph always takes the block form (Gather + batched MatMul)."""
        if exporting():
            return "block"
        if self.auto and not self._records_gradients():
            small = self.in_features * self.out_features < LARGE_LAYER_WEIGHTS
            return "dense" if small and batch <= 16 else "block"
        return self.kernel

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not exporting() and x.shape[-1] != self.in_features:
            raise ValueError(
                f"input has {x.shape[-1]} features in its last dimension (shape {tuple(x.shape)}), "
                f"BlockPathLinear expects {self.in_features}"
            )
        lead = x.shape[:-1]
        x2 = x.reshape(-1, self.in_features)
        if self.call_kernel(x2.shape[0]) == "dense" or (not exporting() and x2.shape[0] == 0):
            W = self._inference_weight() if not self._records_gradients() else self.dense_weight()
            y = F.linear(x2, W, self.bias)
        else:
            y = self.from_feature_major(self.forward_feature_major(self.to_feature_major(x2)))
        return y.reshape(*lead, self.out_features)

    def extra_repr(self) -> str:
        return (
            f"in_features={self.in_features}, out_features={self.out_features}, block={self.block}, "
            f"block_edges={self.num_block_edges}, nnz={self.nnz}, density={self.density:.4f}, "
            f"kernel={'auto' if self.auto else self.kernel}, bias={self.bias is not None}"
        )
