import dataclasses
import os

import pytest
import torch

from paper_repro.experiments import profiles

os.environ.setdefault("MUJOCO_GL", "egl")
# One thread: on a shared 2-core machine two threads per process thrash (measured 10x
# slower for small models), and the DDP and notebook tests run several processes at once.
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.fixture
def isolated(tmp_path, monkeypatch):
    """The cache and the output root under ``tmp_path`` (``io.cache_base``, ``io.out_root``),
    so a test never reads or writes the repository's ``out/`` or ``results/``."""
    monkeypatch.setenv("PAPER_REPRO_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("PAPER_REPRO_OUT", str(tmp_path / "out"))


@pytest.fixture
def tiny():
    """A factory of tiny profiles, ``tiny(**changes)``: the smoke profile on lift alone,
    seed 0, 3 demos, 10 training steps, 2 evaluation episodes, DDPM and MeanFlow, step counts
    1 and 16, alphas 0.1 and 0.15 (every path of the pipeline in seconds). A test module
    changes the defaults by overriding the fixture (``test_films``, ``test_raw``)."""
    fields = dict(name="tiny", sim_tasks=("lift",), real_tasks=(),
                  objectives=("ddpm", "meanflow"), seeds=(0,), sim_demos=3,
                  train_overrides=("train_steps=10", "log_every=5", "val_every=5", "ckpt_every=5",
                                   "val_windows=16"),
                  eval_episodes=2, eval_batch=2, step_counts=(1, 16), alphas=(0.1, 0.15),
                  success_alphas=(0.15,), success_tasks=("lift",))
    return lambda **changes: dataclasses.replace(profiles.PROFILES["smoke"],
                                                 **fields | changes)
