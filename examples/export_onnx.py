"""Export path and sampled nets to ONNX and run them in ONNX Runtime, with timing.

Trains a Sobol' path net (20 paths per input) and a block path net (16 x 16 blocks,
about the same nnz) for one epoch, samples a dense net to integer levels, exports
each in every format it has (fp32, int8, sparse, block and block-int8 for block nets, and auto,
which picks the fastest by a measured rule) and times one batch of 64 in ONNX
Runtime against torch. The logits of every format agree with torch (fp32 to 1e-5;
int8, whose hidden layers are calibrated on 1000 training images as ``mcnn export``
does, in argmax on the test set).

Takes about 10 seconds on 2 cores (measured); ``--small`` about 4 seconds.

    python examples/export_onnx.py [--small] [--out DIR]
"""

import argparse
import tempfile
from pathlib import Path

import numpy as np
import torch

from mcnn import PathMLP
from mcnn.bench.common import timing
from mcnn.data import ArrayDataset, load_dataset
from mcnn.export import FORMATS, OnnxClassifier, export_onnx
from mcnn.quantize import paths_for_fraction, sample_model
from mcnn.train import TrainConfig, train

parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
parser.add_argument("--small", action="store_true", help="a 3000-image subset")
parser.add_argument("--out", default=None, help="folder for the .onnx files (default: a temporary one)")
args = parser.parse_args()

train_set, test_set = load_dataset("fashion-mnist")
if args.small:
    train_set = ArrayDataset(train_set.images[:3000], train_set.labels[:3000], 10, "fashion-mnist-3k")
mean, std = float(train_set.images.mean()), float(train_set.images.std())
path_net = PathMLP((784, 300, 300, 10), walk="sobol", paths_per_input=20, input_mean=mean, input_std=std)
block_net = PathMLP((784, 300, 300, 10), walk="sobol", num_paths=61, block=16, input_mean=mean, input_std=std)
dense = PathMLP((784, 300, 300, 10), walk="dense", input_mean=mean, input_std=std)
for model in (path_net, block_net, dense):
    train(model, train_set, test_set, TrainConfig(epochs=1))
sampled = sample_model(dense, paths_for_fraction(dense, 0.3, "walk", "stratified"), "walk", "stratified")

out = Path(args.out or tempfile.mkdtemp(prefix="mcnn-export-"))
x = test_set.images[:64].numpy()
test_x = test_set.images.numpy()
calibration = train_set.images[:1000].numpy()  # int8 activation ranges, as `mcnn export` takes them
nets = [("path-sobol-20", path_net.eval()), ("block-16", block_net.eval()), ("sampled-30pct", sampled.eval())]
for name, model in nets:
    with torch.no_grad():
        reference = model(torch.from_numpy(test_x)).numpy()
        t_torch = timing(lambda: model(torch.from_numpy(x)), 50, warmup=5).median_ms
    print(f"{name}: torch {t_torch:.3f} ms per batch of 64")
    for fmt in [f for f in FORMATS if not f.startswith("block") or name.startswith("block")]:
        path = export_onnx(model, out / f"{name}-{fmt}.onnx", fmt, calibration=calibration)
        session = OnnxClassifier(path)
        logits = session(test_x)
        agree = float((logits.argmax(1) == reference.argmax(1)).mean())
        error = float(np.abs(logits - reference).max())
        t = timing(lambda: session(x), 50, warmup=5).median_ms
        chosen = session.metadata["format"]
        print(
            f"  {fmt:>10} ({chosen}): {t:.3f} ms, {path.stat().st_size / 1e3:.0f} kB, "
            f"max |logit error| {error:.1e}, argmax agreement {100 * agree:.1f} %"
        )
print(f"files in {out}")
