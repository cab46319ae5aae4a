"""The image training path as it was before issue 44, to time against and test against.

``before_issue_44(True)`` patches it into ``paper_repro``: ``ImageEncoder.prepare`` with the
per-image crop loop (``crop_images``, then a contiguous NCHW copy standardised in place).
``tests/test_perf_equivalence.py`` checks the package against these functions.
"""

from __future__ import annotations

import contextlib
from unittest import mock

import torch

from paper_repro.core import encoders


def crop_images(x: torch.Tensor, size: tuple[int, int], random: bool) -> torch.Tensor:
    """``(N, H, W, C) -> (N, h, w, C)``: an independent random window per image (tops, then
    lefts, from the global torch RNG), or the centre window."""
    n, height, width, _ = x.shape
    h, w = size
    if not random:
        top, left = (height - h) // 2, (width - w) // 2
        return x[:, top : top + h, left : left + w]
    tops = torch.randint(0, height - h + 1, (n,)).tolist()
    lefts = torch.randint(0, width - w + 1, (n,)).tolist()
    return torch.stack(
        [img[t : t + h, l : l + w] for img, t, l in zip(x, tops, lefts, strict=True)]
    )


def prepare(self, obs):
    """``ImageEncoder.prepare`` before issue 44: ``{camera: (B To, 3, h, w)}``."""
    out = {}
    for key in self.image_keys:
        images = crop_images(obs[key].flatten(0, 1), self.crop_sizes[key], self.training)
        x = images.permute(0, 3, 1, 2).contiguous()
        x = x.clone() if x.data_ptr() == images.data_ptr() else x
        out[key] = x.mul_(2.0).sub_(1.0)
    return out


@contextlib.contextmanager
def before_issue_44(active: bool = True):
    """With ``active``, the pre-issue-44 image path patched into ``paper_repro``."""
    if not active:
        yield
        return
    with mock.patch.object(encoders.ImageEncoder, "prepare", prepare):
        yield
