"""The gymnasium adapter passes gymnasium's own ``check_env`` on every task, reproduces the
dm_env episodes seed for seed, and is registered under ``paper_repro/<Task>-v0``."""

import warnings

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")
from gymnasium.utils.env_checker import check_env  # noqa: E402

from paper_repro.robot import envs  # noqa: E402
from paper_repro.robot.envs import gym as pr_gym  # noqa: E402


@pytest.mark.parametrize("task", envs.TASKS)
def test_check_env_passes_on_every_task(task):
    env = pr_gym.make(task, render_mode="rgb_array")
    with warnings.catch_warnings():
        # gymnasium's advice (normalised actions, bounded observations) does not fit absolute
        # end-effector targets and unbounded positions; every other warning is an error
        warnings.simplefilter("error")
        warnings.filterwarnings("ignore", message=".*(symmetric and normalized|infinity|"
                                                   "alternative render modes).*")
        check_env(env, skip_render_check=False)
    env.close()


def test_image_observations_are_uint8_boxes():
    env = pr_gym.make("lift", obs="image")
    space = env.observation_space["agentview_image"]
    assert space.dtype == np.uint8 and space.shape == (84, 84, 3)
    obs, _ = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    env.close()


def test_episodes_match_the_dm_env_and_the_expert_succeeds():
    genv, denv = pr_gym.make("lift"), envs.make("lift")
    obs, info = genv.reset(seed=envs.EVAL_SEED_OFFSET)
    ts = denv.reset(seed=envs.EVAL_SEED_OFFSET)
    for k in ts.observation:
        np.testing.assert_array_equal(obs[k], ts.observation[k])
    expert = envs.scripted_expert(denv, seed=[0, 1])
    terminated = truncated = False
    while not (terminated or truncated):
        action = expert(ts)
        ts = denv.step(action)
        obs, reward, terminated, truncated, info = genv.step(action)
        np.testing.assert_array_equal(obs["object"], ts.observation["object"])
    assert terminated and not truncated and reward == 1.0 and info["is_success"]
    assert info["step"] > 0


def test_truncation_at_the_time_limit_and_unseeded_resets_differ():
    env = pr_gym.make("lift", time_limit=0.2)
    env.reset(seed=0)
    action = np.clip(np.zeros(5, np.float32), env.action_space.low, env.action_space.high)
    done = [env.step(action)[2:4] for _ in range(4)]
    assert done[-1] == (False, True)
    a, _ = env.reset()
    b, _ = env.reset()
    assert not np.array_equal(a["object"], b["object"])


def test_registered_ids_and_robomimic_env_args():
    assert pr_gym.GYM_IDS["pick_place_color"] == "paper_repro/PickPlaceColor-v0"
    env = gymnasium.make("paper_repro/Lift-v0")
    obs, _ = env.reset(seed=1)
    assert "object" in obs
    env.close()
    args = envs.make("can", obs="image").env_args()  # robomimic: type 2 (gym), name, kwargs
    rebuilt = pr_gym.make(args["env_name"], **args["env_kwargs"])
    assert "agentview_image" in rebuilt.observation_space.spaces
    with pytest.raises(ValueError, match="render_mode"):
        pr_gym.make("lift", render_mode="human")
    with pytest.raises(ValueError, match="unknown task"):
        pr_gym.make("nope")
