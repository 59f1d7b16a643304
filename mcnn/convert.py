"""mcnn on a user's own model: ``sparsify`` (path layers before training) and ``compress``
(weight-proportional sampling after training), for any ``nn.Module``.

Both work on the model's linear layers, found by ``linear_chains``: the layers (all,
or those named) in registration order, grouped into chains, maximal runs in which each
layer's in_features equals the previous one's out_features (an MLP head, a transformer
block's two projections). A chain is treated as one network of widths
(n_0, n_1, ..., n_L):

* ``sparsify`` draws one walk of P paths through those widths (Keller & Van keirsbilck,
  MCQMC 2020), so every input of the chain reaches every output, and replaces each
  ``nn.Linear`` by a ``PathLinear`` (or ``BlockPathLinear`` with ``block=B``) on that
  layer's edges, freshly initialised for its actual fan-in (sparse from scratch: the
  dense weights are not carried over; use ``compress`` on a trained model).
* ``compress`` samples the chain with backward walks from its outputs
  (``mcnn.sampling.sample_network``): integer/ternary levels with one scale per neuron
  (``QuantizedLinear``). With ``calibration`` (an input batch of the model), weight
  w_ji is sampled with importance |w_ji| (r_i + r_mean), r_i the RMS of input i over
  the batch and r_mean its mean over the layer's inputs, so samples follow what the
  layer computes on data; the estimate of W diag(r + r_mean) is then divided by
  (r + r_mean), a fixed per-input factor (``QuantizedLinear.input_scale``). The floor
  r_mean matters: with |w_ji| r_i alone, a rarely active input gets the factor 1/r_i,
  which multiplies the sampling error of the neuron feeding it (784/300/300/10 on
  Fashion-MNIST at 10 % of the weights, 3 seeds: 36.0 % accuracy with |w| r, 72.4 %
  with |w| alone, 81.4 % with |w| (r + r_mean); floors of 0.25 and 4 r_mean gave
  74.3 % and 75.2 %).

The rest of the model is untouched, and the input model is never modified (both return
a deep copy). Registration order is only used to pair layers into walks; a chain that
is not a chain of the forward pass is still a correct model, its walk just does not
guarantee end-to-end coverage.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import torch
from torch import nn

from .layers import SparseLinear
from .mlp import path_layers
from .qmc import derive_seed
from .quantize import QuantizedLinear, paths_for_weights, stored_weight
from .sampling import sample_network, scale_inputs

Chain = list[tuple[str, nn.Module]]
CALIBRATION_FLOOR = 1.0  # r_i + CALIBRATION_FLOOR * r_mean: measured best of 0.25, 1, 4 (see above)


def linear_chains(model: nn.Module, names: Sequence[str] | None = None, kinds=(nn.Linear,)) -> list[Chain]:
    """(name, layer) runs of consecutive linear layers whose widths chain, in registration order.

    ``names`` picks layers by their qualified names (``model.named_modules()``); an
    unknown name or a module of another kind is an error that lists the candidates.
    The output projection of ``nn.MultiheadAttention`` is never a candidate: attention
    reads ``out_proj.weight`` directly (``F.multi_head_attention_forward``), so a path
    layer there would break it; its in-projection is a parameter, not a Linear.
    """
    attention = {n for n, m in model.named_modules() if isinstance(m, nn.MultiheadAttention)}
    found = [
        (n, m)
        for n, m in model.named_modules()
        if isinstance(m, kinds) and n and n.rpartition(".")[0] not in attention
    ]
    if names is not None:
        names = list(names)
        available = {n for n, _ in found}
        unknown = [n for n in names if n not in available]
        if unknown:
            listed = ", ".join(n for n, _ in found) or "none"
            raise ValueError(
                f"layers {unknown}: not {' / '.join(k.__name__ for k in kinds)} modules of this "
                f"{type(model).__name__}; its linear layers are: {listed}"
            )
        found = [(n, m) for n, m in found if n in set(names)]
    if not found:
        raise ValueError(f"{type(model).__name__} has no {' / '.join(k.__name__ for k in kinds)} layer")
    chains: list[Chain] = []
    for name, layer in found:
        if chains and chains[-1][-1][1].out_features == layer.in_features:
            chains[-1].append((name, layer))
        else:
            chains.append([(name, layer)])
    return chains


def _replace(model: nn.Module, name: str, new: nn.Module) -> None:
    """Put ``new`` in place of the module at ``name`` and at every other name that refers to
    the same module object (a layer used twice stays one layer, now replaced everywhere)."""
    old = model.get_submodule(name)
    for alias, module in list(model.named_modules(remove_duplicate=False)):
        if module is old and alias:
            parent, _, child = alias.rpartition(".")
            setattr(model.get_submodule(parent) if parent else model, child, new)


def _leave_fused_attention_kernels(model: nn.Module) -> nn.Module:
    """Turn off torch's fused transformer fast path where a path or quantized layer took an
    ``nn.Linear``'s place in a ``TransformerEncoderLayer``.

    In eval under no_grad, ``TransformerEncoderLayer.forward`` (and ``TransformerEncoder``'s
    nested-tensor path) hands ``linear1.weight`` / ``linear2.weight`` as dense matrices to
    ``torch._transformer_encoder_layer_fwd``: a path layer's weight is a vector of edges, a
    ``QuantizedLinear`` has none. torch skips that path when ``activation_relu_or_gelu`` is 0
    (read nowhere else) and when ``use_nested_tensor`` is False, so the layer runs its
    ordinary modules: the same function, the one train mode computes."""
    replaced = {
        id(m)
        for m in model.modules()
        if isinstance(m, nn.TransformerEncoderLayer)
        and not (type(m.linear1) is nn.Linear and type(m.linear2) is nn.Linear)
    }
    for m in model.modules():
        if id(m) in replaced:
            m.activation_relu_or_gelu = 0
        elif isinstance(m, nn.TransformerEncoder) and any(id(layer) in replaced for layer in m.layers):
            m.use_nested_tensor = False
    return model


def _refuse_tied_weights(model: nn.Module, chains: list[Chain]) -> None:
    """A layer whose weight is also another module's parameter (an output head tied to an
    embedding) cannot become a path layer without untying it: refused, naming both."""
    owners: dict = {}
    for name, param in model.named_parameters(remove_duplicate=False):
        owners.setdefault(id(param), []).append(name.rpartition(".")[0])
    for chain in chains:
        for name, layer in chain:
            weight = getattr(layer, "weight", None)
            if not isinstance(weight, nn.Parameter):
                continue
            aliases = {n for n, m in model.named_modules(remove_duplicate=False) if m is layer}
            others = [o for o in owners.get(id(weight), []) if o not in aliases]
            if others:
                raise ValueError(
                    f"layer {name!r}: its weight is tied to {others[0]!r} (one parameter, two modules); "
                    f"a path layer would untie them: leave it out with layers= (the other linear layers)"
                )


def _widths(chain: Chain) -> tuple[int, ...]:
    return (chain[0][1].in_features, *(layer.out_features for _, layer in chain))


def sparsify(
    model: nn.Module,
    walk: str = "sobol",
    paths_per_input: float | None = None,
    num_paths: int | None = None,
    block: int | None = None,
    seed: int = 0,
    layers: Sequence[str] | None = None,
    kernel: str = "auto",
) -> nn.Module:
    """A copy of ``model`` whose ``nn.Linear`` layers are path layers (see the module docstring).

    Give exactly one of ``paths_per_input`` (k: P = k n_0 paths per chain, n_0 its
    input width; with ``block=B``, P = k n_0 / B block paths) and ``num_paths`` (P per
    chain). Chain c draws its walk with seed ``derive_seed(seed, c)``; layers keep their
    bias (or its absence) and their dtype.
    """
    sparse = copy.deepcopy(model)
    chains = linear_chains(sparse, layers)
    _refuse_tied_weights(sparse, chains)
    for c, chain in enumerate(chains):
        linears = [linear for _, linear in chain]
        _, new_layers = path_layers(
            _widths(chain), walk, paths_per_input, num_paths, derive_seed(seed, c), kernel, block=block,
            bias=[linear.bias is not None for linear in linears], dtype=linears[0].weight.dtype,
        )  # fmt: skip
        for (name, linear), new in zip(chain, new_layers):
            _replace(sparse, name, new.to(device=linear.weight.device, dtype=linear.weight.dtype))
    return _leave_fused_attention_kernels(sparse)


def _weight(layer: nn.Module) -> torch.Tensor:
    """The weight sampling reads: an mcnn layer's stored entries only (sparse CSR), so a
    layer too large to hold densely compresses in O(nnz) memory."""
    return stored_weight(layer).float().cpu()


@torch.no_grad()
def input_rms(model: nn.Module, layers: list[nn.Module], calibration) -> list[torch.Tensor]:
    """RMS of each input feature of ``layers`` over one forward pass of ``model`` on
    ``calibration`` (a tensor, or a tuple of the model's positional inputs)."""
    sums = [None] * len(layers)
    counts = [0] * len(layers)

    def hook(i):
        def record(_module, inputs):
            x = inputs[0].detach().float().reshape(-1, inputs[0].shape[-1])
            s = (x.double() ** 2).sum(0)
            sums[i] = s if sums[i] is None else sums[i] + s
            counts[i] += x.shape[0]

        return record

    inputs = tuple(calibration) if isinstance(calibration, (tuple, list)) else (calibration,)
    for x in inputs:
        if torch.is_tensor(x) and x.is_meta:
            raise ValueError("calibration is on the meta device (shapes without data): pass real inputs")
        if torch.is_tensor(x) and x.numel() == 0:
            raise ValueError(f"calibration batch of shape {tuple(x.shape)} is empty: pass at least one input")
    handles = [layer.register_forward_pre_hook(hook(i)) for i, layer in enumerate(layers)]
    was_training = model.training
    try:
        model.eval()
        model(*inputs)
    except (RuntimeError, IndexError, TypeError) as error:  # wrong width, dtype or kind of input
        shapes = [tuple(x.shape) if torch.is_tensor(x) else type(x).__name__ for x in inputs]
        raise ValueError(
            f"calibration: the model's forward pass failed on the calibration batch {shapes} ({error}); "
            "pass a batch of the model's own inputs"
        ) from error
    finally:
        for h in handles:
            h.remove()
        model.train(was_training)
    missing = [i for i, s in enumerate(sums) if s is None]
    if missing:
        raise ValueError(
            f"calibration: {len(missing)} of the layers to compress were not called by the model's forward "
            "pass on the calibration batch; pass an input that runs them, or name the layers"
        )
    for i, s in enumerate(sums):
        if not bool(torch.isfinite(s).all()):
            raise ValueError(f"calibration: the inputs of layer {i} are not finite (NaN/Inf in the batch?)")
        if not bool((s > 0).any()):
            raise ValueError(
                f"calibration: every input of layer {i} is zero on this batch (an all-zero batch?), so "
                "nothing weights the sampling; pass real inputs, or compress without calibration"
            )
    return [(s / max(n, 1)).sqrt() for s, n in zip(sums, counts)]


def compress(
    model: nn.Module,
    fraction: float | None = None,
    paths: int | None = None,
    sampler: str = "sobol",
    method: str = "walk",
    seed: int = 0,
    calibration=None,
    layers: Sequence[str] | None = None,
    return_paths: bool = False,
):
    """A copy of a trained ``model`` whose linear layers (nn.Linear and mcnn path layers)
    are ``QuantizedLinear``: integer/ternary levels and per-neuron scales by sampling.

    Give exactly one of ``fraction`` (each chain keeps at least this share of its
    weights: the smallest path count that does, by ``paths_for_weights``) and
    ``paths`` (backward paths per chain). Chain c samples with seed
    ``derive_seed(seed, c)``; biases are kept. ``return_paths``: (copy, the path count
    of each chain) instead of the copy alone.
    """
    if (fraction is None) == (paths is None):
        raise ValueError(f"give exactly one of fraction={fraction!r} and paths={paths!r}")
    compressed = copy.deepcopy(model)
    chains = linear_chains(compressed, layers, kinds=(nn.Linear, SparseLinear))
    _refuse_tied_weights(compressed, chains)
    rms, counts = None, []
    if calibration is not None:
        flat = [layer for chain in chains for _, layer in chain]
        rms = iter(input_rms(compressed, flat, calibration))
    for c, chain in enumerate(chains):
        weights = [_weight(layer) for _, layer in chain]
        input_scales = [None] * len(chain)
        if rms is not None:
            r = [(ri + CALIBRATION_FLOOR * ri.mean()).float() for ri in (next(rms) for _ in chain)]
            weights = [scale_inputs(w, ri) for w, ri in zip(weights, r)]  # importance |w_ji| (r_i + r_mean)
            input_scales = [torch.where(ri > 0, 1.0 / ri.clamp(min=1e-30), torch.zeros_like(ri)) for ri in r]
        chain_seed = derive_seed(seed, c)
        count = (
            paths if paths is not None else paths_for_weights(weights, fraction, method, sampler, chain_seed)
        )
        counts.append(int(count))
        sampled = sample_network(weights, count, method, sampler, chain_seed)
        for (name, layer), s, scale in zip(chain, sampled, input_scales):
            bias = None if layer.bias is None else layer.bias.detach().float().cpu()
            # the model's dtype and device are kept (float64, fp16, bf16)
            reference = next(p for p in layer.parameters() if p.is_floating_point())
            new = QuantizedLinear.from_sampled(s, bias, input_scale=scale)
            _replace(compressed, name, new.to(dtype=reference.dtype, device=reference.device))
    _leave_fused_attention_kernels(compressed)
    return (compressed, counts) if return_paths else compressed
