"""The package's layers: ``core`` imports without MuJoCo, and imports only go down."""

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import paper_repro
from paper_repro.core import config
from paper_repro.robot import envs

PACKAGE = Path(paper_repro.__file__).parent
CORE_MODULES = sorted(p.stem for p in (PACKAGE / "core").glob("*.py") if p.stem != "__init__")


def test_core_imports_with_mujoco_and_dm_control_blocked():
    """Every core module imports, and its configs validate, in an interpreter where importing
    mujoco or dm_control raises; the blocker itself is checked to bite."""
    script = textwrap.dedent(f"""
        import importlib, sys

        class Blocker:
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in ("mujoco", "dm_control"):
                    raise ImportError(f"blocked: {{name}}")

        sys.meta_path.insert(0, Blocker())
        try:
            import mujoco
        except ImportError as err:
            assert "blocked" in str(err)
        else:
            raise SystemExit("the blocker let mujoco through")
        for name in {CORE_MODULES!r}:
            importlib.import_module(f"paper_repro.core.{{name}}")
        from paper_repro.core import config
        config.TrainConfig(task="can")
        config.EvalConfig(task="square", seed_block="calibration", knobs={{"time_limit": 2.0}})
        from paper_repro import Policy, SamplingConfig, losses, samplers
        assert not any(m.split(".")[0] in ("mujoco", "dm_control") for m in sys.modules)
        print("ok", len({CORE_MODULES!r}))
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["ok", str(len(CORE_MODULES))]
    assert {"config", "losses", "nets", "policy", "samplers"} <= set(CORE_MODULES)


def test_the_core_task_names_are_the_registered_tasks():
    assert config.TASK_NAMES == envs.TASKS


def test_unknown_knobs_are_named_without_building_an_env(monkeypatch):
    monkeypatch.setattr(envs.REGISTRY["lift"], "__init__", None)  # building one would fail
    envs.check_knobs("lift", {"time_limit": 2.0})
    with pytest.raises(ValueError, match=r"unknown knob\(s\) \['speed'\] for task 'lift'"):
        envs.check_knobs("lift", {"time_limit": 2.0, "speed": 3})
