import os

import pytest
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("MPLBACKEND", "Agg")


# Tests use tiny tensors, where intra-op threads only add synchronisation: on a loaded 2-core
# machine one FFT round trip of a 64^2 field took 44 ms with 2 threads and 0.1 ms with 1.
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield
