"""Compress a trained dense net into integer/ternary weights by weight-proportional sampling.

Trains a dense 784/300/300/10 net, then draws backward random walks from the
outputs that pick each predecessor with probability |w_ji| / ||w_j||_1 (stratified
points): the counts m_ji become integer levels and w^_ji = sign(w_ji) m_ji ||w_j||_1 / N_j
is unbiased. Compares with magnitude pruning at the same number of weights, then
fine-tunes only the per-neuron scales for one epoch.

Takes about 15 seconds on 2 cores (measured); ``--small`` (a 3000-image subset, one epoch of
training) about 4 seconds.

    python examples/compress_by_sampling.py [--small]
"""

import argparse

from mcnn import PathMLP
from mcnn.baselines import magnitude_prune
from mcnn.data import ArrayDataset, load_dataset
from mcnn.quantize import (
    fc_density,
    freeze_all_but_scales,
    paths_for_fraction,
    quantization_stats,
    sample_model,
)
from mcnn.train import TrainConfig, evaluate, train

parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
parser.add_argument("--small", action="store_true", help="a 3000-image subset and one epoch")
args = parser.parse_args()

train_set, test_set = load_dataset("fashion-mnist")
if args.small:
    train_set = ArrayDataset(train_set.images[:3000], train_set.labels[:3000], 10, "fashion-mnist-3k")
mean, std = float(train_set.images.mean()), float(train_set.images.std())
dense = PathMLP((784, 300, 300, 10), walk="dense", input_mean=mean, input_std=std)
train(dense, train_set, test_set, TrainConfig(epochs=1 if args.small else 5))
print(f"dense: {100 * evaluate(dense, test_set)['accuracy']:.2f} %")

for fraction in (0.1, 0.3):
    paths = paths_for_fraction(dense, fraction, method="walk", sampler="stratified")
    sampled = sample_model(dense, paths, method="walk", sampler="stratified")
    layer_nnz = [layer.nnz for layer in sampled.layers]
    pruned = magnitude_prune(dense, layer_nnz)  # the same number of weights per layer
    stats = quantization_stats(sampled)
    print(
        f"{100 * fc_density(sampled):4.1f} % of the weights ({paths} paths): "
        f"sampled {100 * evaluate(sampled, test_set)['accuracy']:.2f} %, "
        f"magnitude-pruned {100 * evaluate(pruned, test_set)['accuracy']:.2f} %; "
        f"{100 * stats['ternary_fraction']:.0f} % of neurons ternary, "
        f"{stats['bits_per_weight']:.2f} bits/weight"
    )
    freeze_all_but_scales(sampled)  # only the per-neuron scales train
    tuned = train(sampled, train_set, test_set, TrainConfig(epochs=1, lr=3e-3))
    print(f"      after a scale-only fine-tune epoch: {100 * tuned['test_accuracy']:.2f} %")
