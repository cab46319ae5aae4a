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


def derive_seed(*keys: int) -> int:
    """A 63-bit seed from integer keys (``numpy.random.SeedSequence`` hashing)."""
    return int(np.random.SeedSequence(list(keys)).generate_state(1, np.uint64)[0] >> 1)


def generator(*keys: int) -> torch.Generator:
    """A CPU ``torch.Generator`` seeded with ``derive_seed(*keys)``."""
    return torch.Generator().manual_seed(derive_seed(*keys))
