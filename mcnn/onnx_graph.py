"""ONNX plumbing shared by every mcnn exporter: build a graph, finish it, open it in ORT.

* ``GraphBuilder`` accumulates nodes and initializers with unique names, so an
  exporter writes its graph node by node (``onnx.helper``, opset ``OPSET``) and
  states exactly which kernels ONNX Runtime runs;
* ``finish_model`` turns the builder into a checked ``ModelProto`` with mcnn's
  metadata (``mcnn_version``, ``kind``, ...); ``save_model`` writes it atomically;
* ``open_session`` loads and checks a file, verifies its ``kind`` and opens an ORT
  CPU session with all graph optimisations on.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from . import __version__
from .files import atomic_open

OPSET = 17
ORT_DOMAIN = "com.microsoft"  # ONNX Runtime's contrib operators (version 1)


class GraphBuilder:
    """Accumulates nodes and initializers with unique names."""

    def __init__(self):
        self.nodes, self.inits, self.count = [], [], 0
        self.domains = set()  # operator domains besides ONNX's own that the nodes use

    def name(self, hint: str) -> str:
        self.count += 1
        return f"{hint}_{self.count}"

    def const(self, hint: str, array: np.ndarray) -> str:
        name = self.name(hint)
        self.inits.append(numpy_helper.from_array(np.ascontiguousarray(array), name))
        return name

    def op(self, op_type: str, inputs, hint: str | None = None, outputs: int = 1, domain: str = "", **attrs):
        """Append a node (``domain``: "" for ONNX's own ops, ``ORT_DOMAIN`` for ONNX
        Runtime's contrib ops); its output name, or names if ``outputs`` > 1."""
        names = [self.name(hint or op_type.lower()) for _ in range(outputs)]
        self.nodes.append(helper.make_node(op_type, list(inputs), names, domain=domain or None, **attrs))
        if domain:
            self.domains.add(domain)
        return names[0] if outputs == 1 else names


def finish_model(
    g: GraphBuilder,
    name: str,
    inputs: dict[str, list],
    outputs: dict[str, tuple[str, list]],
    metadata: dict,
) -> onnx.ModelProto:
    """The checked model of ``g``'s nodes.

    ``inputs``: {name: shape} (float32); ``outputs``: {graph name: (node output, shape)},
    each joined by an Identity; ``metadata`` (stringified) joins ``mcnn_version`` and
    ``opset`` in the model's properties.
    """
    nodes = list(g.nodes) + [helper.make_node("Identity", [src], [dst]) for dst, (src, _) in outputs.items()]
    graph = helper.make_graph(
        nodes,
        name,
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, s) for n, s in inputs.items()],
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, s) for n, (_, s) in outputs.items()],
        g.inits,
    )
    proto = helper.make_model(
        graph,
        opset_imports=[helper.make_opsetid("", OPSET)]
        + [helper.make_opsetid(d, 1) for d in sorted(g.domains)],
        producer_name="mcnn",
        producer_version=__version__,
    )
    meta = {"mcnn_version": __version__, "opset": str(OPSET)}
    meta.update({k: str(v) for k, v in metadata.items()})
    helper.set_model_props(proto, meta)
    onnx.checker.check_model(proto, full_check=True)
    return proto


def save_model(proto: onnx.ModelProto, path) -> Path:
    """Write ``proto`` to ``path`` atomically; returns the path."""
    path = Path(path)
    with atomic_open(path, "wb") as f:
        f.write(proto.SerializeToString())
    return path


def _check_finite_initializers(proto, path, hint: str) -> None:
    """Every floating-point initializer holds finite numbers (mcnn never writes NaN or Inf
    weights, so a file that holds them is damaged)."""
    from onnx import numpy_helper

    for init in proto.graph.initializer:
        if init.data_type in (onnx.TensorProto.FLOAT, onnx.TensorProto.DOUBLE, onnx.TensorProto.FLOAT16):
            values = numpy_helper.to_array(init)
            if not np.isfinite(values).all():
                bad = int((~np.isfinite(values)).sum())
                raise ValueError(f"{path}: initializer {init.name!r} holds {bad} NaN/Inf values (a damaged "
                                 f"file); {hint}")  # fmt: skip


def open_session(path, kind: str, hint: str, threads=None, optimized_model_path=None) -> tuple[object, dict]:
    """(ORT InferenceSession, metadata) of a checked mcnn model file of ``kind``.

    ``threads``: intra-op threads, None for ORT's default (one per core), or a
    function of the file's metadata that returns either.

    A missing file, a file that is not ONNX, and a model of another kind are clear
    errors (``hint`` says how to make the right file); files written before ``kind``
    was recorded count as classifiers.
    """
    import onnxruntime as ort

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such ONNX file; {hint}")
    try:
        proto = onnx.load(str(path))
        onnx.checker.check_model(proto)
    except Exception as err:  # onnx raises DecodeError, ValidationError, ...
        raise ValueError(f"{path}: not a valid ONNX model ({type(err).__name__}: {err}); {hint}") from err
    _check_finite_initializers(proto, path, hint)
    metadata = {p.key: p.value for p in proto.metadata_props}
    found = metadata.get("kind", "classifier")
    if found != kind:
        raise ValueError(f"{path}: an mcnn {found} model, not a {kind} (metadata kind={found!r}); {hint}")
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.log_severity_level = 3  # errors only (not the optimized-model notice)
    if callable(threads):
        threads = threads(metadata)
    if threads:
        options.intra_op_num_threads = threads
    if optimized_model_path:
        options.optimized_model_filepath = str(optimized_model_path)
    try:
        session = ort.InferenceSession(proto.SerializeToString(), options, providers=["CPUExecutionProvider"])
    except Exception as err:  # ORT's Fail / InvalidGraph / ... on a damaged graph that onnx accepts
        raise ValueError(
            f"{path}: ONNX Runtime cannot load this model ({type(err).__name__}: {err}); {hint}"
        ) from None
    return session, metadata


def run_session(session, feeds: dict, path, hint: str) -> list:
    """``session.run(None, feeds)``; a graph that fails on valid inputs (a damaged file
    whose shapes do not fit: ORT's Fail or RuntimeException) is a ValueError naming it."""
    try:
        return session.run(None, feeds)
    except Exception as err:
        raise ValueError(
            f"{path}: the model fails on valid inputs ({type(err).__name__}: {str(err)[:300]}); a damaged "
            f"file? {hint}"
        ) from None
