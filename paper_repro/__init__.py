"""paper_repro: reproducibility package for *HybridFlow: A Two-Step Generative Policy*.

Time convention everywhere: ``t = 1`` is noise, ``t = 0`` is data,
``z_t = (1 - t) x + t e`` and the conditional velocity is ``v = e - x``.

Four layers, each a subpackage that imports only the ones below it:
``core`` (nets, objectives, samplers, the policy, data, configs; no MuJoCo) <- ``robot``
(the MuJoCo tasks, demonstrations, encoders' pretraining) <- ``runs`` (train, evaluate,
bench, videos) <- ``experiments`` (the staged reproduction, its cache, the claims). ``viz``
and ``cli`` sit on top. The public names below are re-exported here and imported lazily, so
``import paper_repro`` stays cheap and ``paper_repro.core`` does not pull in MuJoCo or rerun.
"""

import importlib
import os

# headless rendering by default; it must precede the first mujoco import, which any submodule
# may make (provenance records mujoco's version), so it lives here and not in ``envs``
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"

# public name -> (module that defines it, attribute; None: the module itself)
_EXPORTS = {
    "config": ("paper_repro.core.config", None),
    "nets": ("paper_repro.core.nets", None),
    "losses": ("paper_repro.core.losses", None),
    "recipes": ("paper_repro.core.recipes", None),
    "samplers": ("paper_repro.core.samplers", None),
    "toy": ("paper_repro.core.toy", None),
    "data": ("paper_repro.core.data", None),
    "policy": ("paper_repro.core.policy", None),
    "provenance": ("paper_repro.core.provenance", None),
    "envs": ("paper_repro.robot.envs", None),
    "demos": ("paper_repro.robot.demos", None),
    "Policy": ("paper_repro.core.policy", "Policy"),
    "SamplingConfig": ("paper_repro.core.config", "SamplingConfig"),
    "TrainConfig": ("paper_repro.core.config", "TrainConfig"),
    "EvalConfig": ("paper_repro.core.config", "EvalConfig"),
    "train": ("paper_repro.runs.train", "train"),
    "evaluate": ("paper_repro.runs.evaluate", "evaluate"),
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    module, attr = _EXPORTS[name]
    value = importlib.import_module(module)
    return value if attr is None else getattr(value, attr)


def __dir__():
    return sorted({*globals(), *_EXPORTS})
