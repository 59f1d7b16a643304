"""Model registry: every model is rebuilt from a plain dict (its ``model_config``).

Checkpoints store that dict next to the state dict, so any model (path MLP, dense
baseline, LeNet-5, or a sampled integer/ternary version of one) loads the same way.

* ``path-mlp`` (default): ``PathMLP(**config)``;
* ``quantized-mlp``: ``QuantizedMLP`` shells sized by ``layer_nnz``, filled by the
  state dict;
* ``lenet5``: LeNet-5 style conv net whose classifier is a path MLP or quantized MLP.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .layers import uniform_init_
from .mlp import MLP, Normalize, PathMLP


class LeNet5(nn.Module):
    """LeNet-5 style net for 28x28 images given as (B, 784) floats in [0, 1].

    conv 5x5 (6, pad 2) - ReLU - max-pool 2 - conv 5x5 (16) - ReLU - max-pool 2 -
    flatten (16*5*5 = 400) - classifier MLP 400/120/84/10 (LeCun et al. 1998, with ReLU
    and max-pooling as commonly trained today). Only the classifier is path-sparse or
    sampled; the conv layers stay as they are.
    """

    def __init__(self, classifier: MLP, input_mean: float = 0.0, input_std: float = 1.0, seed: int = 0):
        super().__init__()
        if classifier.sizes[0] != 400:
            raise ValueError(f"LeNet5's classifier must take 400 features, not {classifier.sizes[0]}")
        self.normalize = Normalize(input_mean, input_std)
        self.features = nn.Sequential(
            nn.Conv2d(1, 6, 5, padding=2),
            nn.ReLU(),
            nn.MaxPool2d(2),
            nn.Conv2d(6, 16, 5),
            nn.ReLU(),
            nn.MaxPool2d(2),
            nn.Flatten(),
        )
        self.classifier = classifier
        generator = torch.Generator().manual_seed(seed)
        with torch.no_grad():  # nn.Conv2d's default U(-1/sqrt(fan_in), 1/sqrt(fan_in)), seeded
            for conv in (self.features[0], self.features[3]):
                bound = 1.0 / math.sqrt(conv.weight[0].numel())
                uniform_init_(conv.weight, bound, generator)
                uniform_init_(conv.bias, bound, generator)

    @property
    def layers(self):
        """The fully connected layers (those that sampling and path walks touch)."""
        return self.classifier.layers

    @property
    def nnz(self) -> int:
        return self.classifier.nnz

    @property
    def dense_nnz(self) -> int:
        return self.classifier.dense_nnz

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.normalize(x).reshape(-1, 1, 28, 28)  # (B, 1, 28, 28)
        return self.classifier(self.features(h))  # (B, 10)


def build_model(config: dict) -> nn.Module:
    """Rebuild a model from its ``model_config`` dict."""
    config = dict(config)
    kind = config.pop("kind", "path-mlp")
    if kind == "path-mlp":
        return PathMLP(**config)
    if kind == "quantized-mlp":
        from .quantize import QuantizedMLP

        return QuantizedMLP(**config)
    if kind == "lenet5":
        classifier = build_model(config.pop("classifier"))
        return LeNet5(classifier, **config)
    raise ValueError(f"model kind {kind!r}: expected path-mlp, quantized-mlp or lenet5")
