"""PathLinear as a drop-in for nn.Linear inside your own model.

A small CNN of your own, whose classifier's two linear layers are replaced by
PathLinear layers over Sobol' paths (a walk drawn through 1024 -> 256 -> 10), trained
with a plain torch loop: nothing else changes. Compared with the same CNN holding
nn.Linear layers.

Takes about 25 seconds on 2 cores (2 epochs) (measured); ``--small`` (a 3000-image subset, one
epoch) about 5 seconds.

    python examples/pathlinear_in_your_cnn.py [--small]
"""

import argparse

import torch
import torch.nn.functional as F
from torch import nn

from mcnn import PathLinear, edges_from_paths, generate_paths
from mcnn.data import load_dataset


class SmallCNN(nn.Module):
    def __init__(self, sparse: bool):
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv2d(1, 16, 3, padding=1),
            nn.ReLU(),
            nn.MaxPool2d(2),  # (16, 14, 14)
            nn.Conv2d(16, 16, 3, padding=1),
            nn.ReLU(),
            nn.MaxPool2d(2),  # (16, 7, 7)
        )
        if sparse:  # one walk through both layers: every path joins an input to an output
            paths = generate_paths((784, 256, 10), paths_per_input=8, walk="sobol", seed=0)
            e1, e2 = edges_from_paths(paths)
            self.fc1, self.fc2 = PathLinear(784, 256, e1), PathLinear(256, 10, e2)
        else:
            self.fc1, self.fc2 = nn.Linear(784, 256), nn.Linear(256, 10)

    def forward(self, x):  # x: (B, 784) pixels in [0, 1]
        h = self.features(x.view(-1, 1, 28, 28)).flatten(1)  # (B, 784)
        return self.fc2(torch.relu(self.fc1(h)))


parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
parser.add_argument("--small", action="store_true", help="a 3000-image subset and one epoch")
args = parser.parse_args()
train_set, test_set = load_dataset("fashion-mnist")
n = 3000 if args.small else len(train_set)
torch.manual_seed(0)
for sparse in (False, True):
    model = SmallCNN(sparse)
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
    with torch.no_grad():
        accuracy = (model(test_set.images).argmax(1) == test_set.labels).float().mean()
    fc_weights = sum(
        p.numel() for name, p in model.named_parameters() if name.endswith("weight") and "fc" in name
    )
    print(
        f"{'PathLinear' if sparse else 'nn.Linear':>10} classifier: {fc_weights} weights, "
        f"test accuracy {100 * accuracy:.2f} %"
    )
