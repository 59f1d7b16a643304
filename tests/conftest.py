import warnings

import pytest
import torch

warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta state")


@pytest.fixture(autouse=True)
def _deterministic_threads():
    torch.manual_seed(0)
    yield
