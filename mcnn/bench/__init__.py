"""Benchmarks that write JSON/CSV plus a PNG plot (``mcnn bench ...``; under ``runs/`` unless
``--out`` names another folder: the committed results are in ``benchmarks/``).

* ``paths.accuracy_vs_paths``: accuracy of path networks against paths per input;
* ``kernels.kernel_crossover``: PathLinear CSR vs dense-masked kernel;
* ``sampling.sampling_benchmark``: accuracy of sampled integer/ternary networks
  against the share of weights kept, with magnitude pruning and TWN baselines;
* ``inference.inference_benchmark``: torch and ONNX Runtime latency of every format;
* ``scaling.scaling_benchmark``: dense against path networks as the width grows;
* ``processes.processes_benchmark``: training throughput against process count;
* ``peers``: the SparseLab and rigl-torch rows at an mcnn row's per-layer nnz;
* ``common``: machine facts, the one timer (``timing``), log-log slopes, pyplot.
"""
