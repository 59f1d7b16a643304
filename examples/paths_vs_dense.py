"""Sparse from scratch: path networks against their dense twin on Fashion-MNIST.

Draws 784/300/300/10 networks as Sobol' and uniform random walks with k paths per
input pixel (P = 784 k paths, each adding one edge per layer), trains each and the
dense baseline with the same loop, and prints accuracy against the share of weights
kept. The idea of Keller & Van keirsbilck (MCQMC 2020) in a few lines.

Takes about 20 seconds on 2 cores (3 epochs) (measured); ``--small`` (a 3000-image subset, one
epoch) takes about 4 seconds.

    python examples/paths_vs_dense.py [--small]
"""

import argparse

from mcnn import PathMLP
from mcnn.data import ArrayDataset, load_dataset
from mcnn.train import TrainConfig, train

parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
parser.add_argument("--small", action="store_true", help="a 3000-image subset and one epoch")
args = parser.parse_args()

train_set, test_set = load_dataset("fashion-mnist")
if args.small:
    train_set = ArrayDataset(train_set.images[:3000], train_set.labels[:3000], 10, "fashion-mnist-3k")
mean, std = float(train_set.images.mean()), float(train_set.images.std())
config = TrainConfig(epochs=1 if args.small else 3, seed=0)

print(f"{'walk':>8} {'k':>4} {'weights kept':>13} {'test accuracy':>14}")
for walk, k in [("sobol", 10), ("sobol", 50), ("uniform", 10), ("uniform", 50), ("dense", None)]:
    model = PathMLP((784, 300, 300, 10), walk=walk, paths_per_input=k, seed=0, input_mean=mean, input_std=std)
    metrics = train(model, train_set, test_set, config)
    kept = 100 * model.nnz / model.dense_nnz
    print(f"{walk:>8} {k or '-':>4} {kept:>12.1f}% {100 * metrics['test_accuracy']:>13.2f}%")
