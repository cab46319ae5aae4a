import os

import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")
# One thread: on a shared 2-core machine two threads per process thrash (measured 10x
# slower for small models), and the DDP and notebook tests run several processes at once.
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
