"""Derived seeds: every random draw of the package is a function of a few integer keys.

``derive_seed(seed, stream, step, ...)`` hashes the keys with ``numpy.random.SeedSequence``
into a 63-bit seed, so independent streams (data order, loss noise, augmentation,
validation noise) never share draws and a run can be replayed from any step. The stream
constants below are the second key of every training draw.
"""

from __future__ import annotations

import numpy as np
import torch

DATA, LOSS, AUG, VAL = 1, 2, 3, 4  # seed streams of a training run

# episode seed blocks of the tasks (``paper_repro.robot.envs`` re-exports them)
DEMO_SEED_OFFSET = 0  # demo episode seeds: 0 .. 999_999
SEED_BLOCK = 1_000_000  # episode seeds per block
EVAL_SEED_OFFSET = 1_000_000  # test evaluation episode seeds start here
CALIBRATION_SEED_OFFSET = 2_000_000  # calibration evaluation episode seeds start here
SEED_BLOCKS = {"test": EVAL_SEED_OFFSET, "calibration": CALIBRATION_SEED_OFFSET}


def derive_seed(*keys: int) -> int:
    """A 63-bit seed from integer keys (``numpy.random.SeedSequence`` hashing)."""
    return int(np.random.SeedSequence(list(keys)).generate_state(1, np.uint64)[0] >> 1)


def generator(*keys: int) -> torch.Generator:
    """A CPU ``torch.Generator`` seeded with ``derive_seed(*keys)``."""
    return torch.Generator().manual_seed(derive_seed(*keys))
