"""mcnn on a model of your own: sparsify it, train it, compress it, export it with torch.onnx.

A plain CNN written with nn.Linear layers (nothing from mcnn inside), then:

1. ``mcnn.sparsify``: its two linear layers become PathLinear layers over one Sobol'
   walk through 784 -> 256 -> 10 (sparse from scratch); trained with a plain torch loop;
2. ``mcnn.compress``: the trained layers sampled into integer/ternary levels with
   per-neuron scales, importance |w| x RMS(input) measured on a calibration batch;
3. ``torch.onnx.export`` of both models, run in ONNX Runtime, outputs compared with torch.

Takes about 20 seconds on 2 cores (2 epochs; measured: 86.45 % sparsified with 8832
classifier weights, 81.46 % compressed to 6099 levels); ``--small`` (a 3000-image subset,
one epoch) about 10 seconds.

    python examples/sparsify_your_model.py [--small] [--out DIR]
"""

import argparse
import tempfile
import warnings
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch
import torch.nn.functional as F
from torch import nn

import mcnn
from mcnn.data import load_dataset


class YourCNN(nn.Module):
    def __init__(self):
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv2d(1, 16, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2),  # (16, 14, 14)
            nn.Conv2d(16, 16, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2),  # (16, 7, 7)
        )  # fmt: skip
        self.fc1, self.fc2 = nn.Linear(784, 256), nn.Linear(256, 10)

    def forward(self, x):  # x: (B, 784) pixels in [0, 1]
        h = self.features(x.view(-1, 1, 28, 28)).flatten(1)
        return self.fc2(torch.relu(self.fc1(h)))


def accuracy(model, images, labels) -> float:
    with torch.no_grad():
        return 100 * float((model(images).argmax(1) == labels).float().mean())


def fc_weights(model) -> int:
    return sum(mcnn.layers.layer_nnz(m) for m in (model.fc1, model.fc2))


parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
parser.add_argument("--small", action="store_true", help="a 3000-image subset and one epoch")
parser.add_argument("--out", type=Path, default=None, help="folder for the .onnx files (default: a temp dir)")
args = parser.parse_args()
train_set, test_set = load_dataset("fashion-mnist")
n = 3000 if args.small else len(train_set)
torch.manual_seed(0)

model = mcnn.sparsify(YourCNN(), walk="sobol", paths_per_input=8, seed=0)
optimizer = torch.optim.Adam(model.parameters(), lr=2e-3)
for _epoch in range(1 if args.small else 2):
    order = torch.randperm(n)
    for i in range(0, n, 128):
        idx = order[i : i + 128]
        loss = F.cross_entropy(model(train_set.images[idx]), train_set.labels[idx])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
model.eval()
print(
    f"sparsified: {fc_weights(model)} classifier weights (dense: 203264), "
    f"test accuracy {accuracy(model, test_set.images, test_set.labels):.2f} %"
)

compressed = mcnn.compress(model, fraction=0.03, calibration=train_set.images[:1000], seed=0)
print(
    f"compressed: {fc_weights(compressed)} integer levels, "
    f"test accuracy {accuracy(compressed, test_set.images, test_set.labels):.2f} %"
)

# torch 2.13's exporter warns about its own use of a deprecated pytree API (not ours)
warnings.filterwarnings("ignore", message=".*LeafSpec.*is deprecated", category=FutureWarning)
out = args.out or Path(tempfile.mkdtemp())
out.mkdir(parents=True, exist_ok=True)
x = test_set.images[:256]
for name, net in (("sparsified", model), ("compressed", compressed)):
    path = out / f"{name}.onnx"
    batch = torch.export.Dim("batch")
    torch.onnx.export(
        net,
        (x,),
        path,
        input_names=["images"],
        output_names=["logits"],
        dynamic_shapes=({0: batch},),
        verbose=False,
        external_data=False,  # one self-contained file
    )
    session = ort.InferenceSession(path)
    logits = session.run(None, {"images": x.numpy()})[0]
    with torch.no_grad():
        error = float(np.abs(logits - net(x).numpy()).max())
    print(
        f"{name}: {path.name} ({path.stat().st_size} bytes) in ONNX Runtime, max |ORT - torch| = {error:.1e}"
    )
