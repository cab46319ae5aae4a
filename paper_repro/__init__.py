"""paper_repro: reproducibility package for *HybridFlow: A Two-Step Generative Policy*.

Time convention everywhere: ``t = 1`` is noise, ``t = 0`` is data,
``z_t = (1 - t) x + t e`` and the conditional velocity is ``v = e - x``.

Submodules are imported lazily so ``import paper_repro`` stays cheap and the core does
not pull in MuJoCo or rerun.
"""

import importlib
import os

# headless rendering by default; it must precede the first mujoco import, which any submodule
# may make (provenance records mujoco's version), so it lives here and not in ``envs``
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"

_SUBMODULES = (
    "config", "nets", "losses", "samplers", "toy", "data", "policy", "train", "evaluate",
    "envs", "demos", "cli", "viz", "provenance",
)


def __getattr__(name):
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
