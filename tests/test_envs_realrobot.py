"""The real-robot stand-ins: pick_place_color (colours, vision-only observations) and
fabric_fold (flex cloth, attachment grasps, fold metric), and their filmstrips.

The generic per-task checks (spec, determinism, state round trip, expert on 5 seeds, time
limit, bad actions) run over every registered task in ``test_envs.py``.
"""

import colorsys
import json

import h5py
import mujoco
import numpy as np
import pytest

from paper_repro.robot import demos, envs
from paper_repro.robot.envs import fabric_fold, filmstrip, pick_place_color

PROPRIO = {"robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"}


def _run_expert(env, seed, until=None):
    """Run the scripted expert; stop at the end or once ``until(env)`` holds."""
    ts = env.reset(seed=seed)
    expert = envs.scripted_expert(env, seed=[seed, 1])
    while not ts.last() and not (until and until(env)):
        ts = env.step(expert(ts))
    return ts


def _object_pixels_mean(env, image, camera="agentview"):
    """Mean RGB (3,) of the block's pixels in ``image`` (a frame of ``camera``)."""
    r = mujoco.Renderer(env.model, *image.shape[:2])
    r.enable_segmentation_rendering()
    r.update_scene(env.data, camera=camera)
    seg = r.render()
    r.close()
    mask = (seg[..., 0] == env.model.geom("block_0").id) & \
        (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM))
    assert mask.sum() >= 10, "block barely visible"
    return image[mask].mean(0)


# ----------------------------------------------------------------------------- pick_place_color


def test_unknown_color_lists_valid():
    with pytest.raises(ValueError, match="color must be one of.*black.*orange.*pink"):
        envs.make("pick_place_color", color="green")


def test_image_obs_has_no_object_pose():
    env = envs.make("pick_place_color", seed=0, obs="image")
    obs = env.reset().observation
    assert set(obs) == PROPRIO | {"agentview_image", "robot0_eye_in_hand_image"}
    assert set(env.observation_spec()) == set(obs)
    assert env.model.cam_fovy[env.model.camera("robot0_eye_in_hand").id] == \
        pick_place_color.FISHEYE_FOVY
    flat = np.concatenate([obs[k] for k in sorted(PROPRIO)])
    for x in env.block_pose()[:2]:  # the block's x, y appear nowhere in the low-dim inputs
        assert not np.isclose(flat, x, atol=1e-4).any()
    env.close()


def test_colors_render_differently():
    means = {}
    for color in pick_place_color.COLORS:
        env = envs.make("pick_place_color", seed=0, obs="image", color=color)
        ts = env.reset(seed=0)
        means[color] = _object_pixels_mean(env, ts.observation["agentview_image"])
        env.close()
    black, orange, pink = means["black"], means["orange"], means["pink"]
    assert black.max() < 60
    assert orange[0] > orange[1] > orange[2] and orange[0] - orange[2] > 100
    assert pink[2] > pink[1] and pink[2] - orange[2] > 80  # pink is orange + blue
    for a in means:
        for b in means:
            if a < b:
                assert np.linalg.norm(means[a] - means[b]) > 60, (a, b)


def test_same_seed_same_scene_for_every_color():
    """The OOD colour runs on the very initial states of the training colours."""
    states, lights = [], []
    for color in ("train", *pick_place_color.COLORS):
        env = envs.make("pick_place_color", color=color)
        env.reset(seed=11)
        states.append(env.get_state())
        info = env.episode_info()
        assert info["color"] == (color if color != "train" else info["color"])
        lights.append({k: v for k, v in info.items() if k not in ("color", "object_rgb")})
    for s, light in zip(states[1:], lights[1:], strict=True):
        np.testing.assert_array_equal(s, states[0])
        assert light == lights[0]


def test_train_colors_mix_and_visuals_vary():
    env = envs.make("pick_place_color")
    infos = []
    for seed in range(12):
        env.reset(seed=seed)
        infos.append(env.episode_info())
    assert {i["color"] for i in infos} == set(pick_place_color.TRAIN_COLORS)
    assert len({i["table_texture"] for i in infos}) > 1
    assert len({i["light_diffuse"] for i in infos}) == len(infos)
    json.dumps(infos)  # JSON-able, as the demo writer needs
    env.reset(seed=3)
    first = env.episode_info()
    env.reset(seed=3)
    assert env.episode_info() == first


def test_pink_expert_and_phases():
    env = envs.make("pick_place_color", color="pink")
    for seed in (0, 1, 2):
        seen = []
        ts = env.reset(seed=seed)
        expert = envs.scripted_expert(env, seed=[seed, 1])
        while not ts.last():
            ts = env.step(expert(ts))
            if env.phase() not in seen:
                seen.append(env.phase())
        assert env.is_success(), f"seed {seed}"
        assert seen[-1] == "place" and seen[:3] == ["initial", "grasp", "transport"]


def test_pick_place_clearance_none_drops_only_the_withdrawal_test():
    """``clearance=None``: the episode succeeds once the block rests released on the plate,
    with the grasp point still below the withdrawal height; the default waits for it."""
    ends = {}
    for clearance in (None, pick_place_color.CLEARANCE):
        env = envs.make("pick_place_color", clearance=clearance)
        ts, steps = env.reset(seed=3), 0
        expert = envs.scripted_expert(env, seed=[3, 1])
        while not ts.last():
            assert not env.is_success()
            ts, steps = env.step(expert(ts)), steps + 1
        assert env.is_success()
        block = env.block_pose()
        above_top = env.grippers[0].eef_pos(env.data)[2] - block[2] - env.knobs.block_half_height
        ends[clearance] = steps, above_top
        assert env.grippers[0].touching(env.data, env.geom_ids("block")) == 0
    (short, low), (full, high) = ends[None], ends[pick_place_color.CLEARANCE]
    assert short < full and low < pick_place_color.CLEARANCE < high
    with pytest.raises(ValueError, match="clearance"):
        envs.make("pick_place_color", clearance=-0.01)


def test_pick_place_expert_is_multimodal():
    """The expert closes across either face axis: wrist-vs-block yaw (mod pi) takes 2 values."""
    from paper_repro.robot.envs import geometry

    env = envs.make("pick_place_color")
    modes = set()
    for seed in range(8):
        ts = env.reset(seed=seed)
        block_yaw = geometry.quat_to_yaw(env.block_pose()[3:])
        expert = envs.scripted_expert(env, seed=[seed, 1])
        action = expert(ts)
        while action[4] < 0.5:  # up to the first closing command: the grasp yaw is set
            ts = env.step(action)
            action = expert(ts)
        modes.add(int(round(((action[3] - block_yaw) % np.pi) / (np.pi / 2))) % 2)
    assert modes == {0, 1}


def test_demo_file_records_episode_info(tmp_path):
    path = tmp_path / "ppc.hdf5"
    demos.collect("pick_place_color", 1, path, obs="image")
    with h5py.File(path, "r") as f:
        g = f["data/demo_0"]
        info = json.loads(g.attrs["episode_info"])
        assert info["color"] in pick_place_color.TRAIN_COLORS
        assert "object" not in g["obs"]
        img = g["obs/robot0_eye_in_hand_image"]
        assert img.dtype == np.uint8 and img.compression == "gzip" and img.chunks[0] > 1


# ----------------------------------------------------------------------------- fabric_fold


def test_fold_metric_false_flat_true_after_expert():
    env = envs.make("fabric_fold")
    env.reset(seed=0)
    assert not env.is_success()
    assert env.fold_error() > 0.1  # flat: mirrored vertices are up to a cloth side apart
    ts = _run_expert(env, seed=0)
    assert ts.last() and env.is_success()
    assert env.fold_error() < env.knobs.fold_tol
    assert env.data.flexvert_xpos[:, 2].max() < env.knobs.flat_height


def test_fold_not_success_while_held():
    env = envs.make("fabric_fold")
    _run_expert(env, seed=1, until=lambda e: e.phase() == "right_grasp")
    assert env.held_vertex(0) is not None and env.held_vertex(1) is not None
    assert not env.is_success()


def test_fabric_low_dim_keypoints_and_image_obs():
    env = envs.make("fabric_fold", seed=2)
    obs = env.reset().observation
    kp = obs["object"].reshape(len(fabric_fold.KEYPOINTS), 3)
    p = env.vertices()
    np.testing.assert_allclose(kp[0], p[0, 0], atol=1e-6)  # near-right corner first
    np.testing.assert_allclose(kp[4], p[-1, -1], atol=1e-6)
    side = np.linalg.norm(kp[2] - kp[0])
    assert side == pytest.approx(fabric_fold.CLOTH_SIZE, rel=0.02)
    img = envs.make("fabric_fold", seed=2, obs="image")
    obs = img.reset().observation
    assert "object" not in obs
    assert {"robot1_eef_pos", "robot1_gripper_qpos", "robot1_eye_in_hand_image"} <= set(obs)
    img.close()


def test_grasp_attaches_only_near_the_cloth_and_releases():
    env = envs.make("fabric_fold", seed=0)
    env.reset()
    a = env.action_spec()
    hover = np.array([-0.2, 0.16, 0.15, np.pi / 2, 1.0, -0.2, -0.16, 0.2, np.pi / 2, 0.0],
                     np.float32)
    for _ in range(15):  # robot0 closes 15 cm above the cloth: nothing to grab
        env.step(np.clip(hover, a.minimum, a.maximum))
    assert env.held_vertex(0) is None
    corner = env.vertices()[0, -1]
    at = hover.copy()
    at[:3] = [corner[0], corner[1], corner[2] + 0.025]
    at[4] = 0.0
    for _ in range(30):  # open, go down onto the corner
        env.step(at)
    at[4] = 1.0
    for _ in range(10):  # close
        env.step(at)
    assert env.held_vertex(0) == env.grid[0, -1]
    at[4] = 0.0
    for _ in range(10):
        env.step(at)
    assert env.held_vertex(0) is None


def test_state_round_trip_with_active_grasps():
    env = envs.make("fabric_fold")
    _run_expert(env, seed=3, until=lambda e: e.phase() == "right_grasp")
    state = env.get_state()
    actions = [env.action_spec().minimum + 0.5 * (env.action_spec().maximum
                                                  - env.action_spec().minimum)] * 3
    after = [env.step(a).observation["object"] for a in actions]
    other = envs.make("fabric_fold", seed=50)
    other.reset()
    other.set_state(state)
    assert other.held_vertex(0) is not None and other.held_vertex(1) is not None
    for a, ref in zip(actions, after, strict=True):
        np.testing.assert_array_equal(other.step(a).observation["object"], ref)


# ----------------------------------------------------------------------------- filmstrips


def test_filmstrip_pick_place(tmp_path):
    env = envs.make("pick_place_color", color="pink")
    strip = filmstrip.filmstrip(env, seed=0, path=tmp_path / "a.png")
    size = filmstrip.FRAME_SIZE
    assert strip.shape == (size, 4 * size, 3) and strip.dtype == np.uint8
    shot = filmstrip.capture(env, seed=0, size=64)
    assert shot["phases"] == pick_place_color.PHASES and shot["success"]
    assert all(s is not None for s in shot["steps"]) and shot["steps"] == sorted(shot["steps"])
    frames = shot["frames"]
    assert all(not np.array_equal(frames[i], frames[i + 1]) for i in range(3))
    filmstrip.save_png(shot, tmp_path / "b.png")
    filmstrip.save_png(shot, tmp_path / "c.png")
    assert (tmp_path / "b.png").read_bytes() == (tmp_path / "c.png").read_bytes()
    assert (tmp_path / "a.png").stat().st_size > 1000


def test_filmstrip_fabric_and_missing_phases():
    env = envs.make("fabric_fold")
    shot = filmstrip.capture(env, seed=0, size=48)
    assert shot["phases"] == fabric_fold.PHASES and shot["success"]
    assert all(s is not None for s in shot["steps"])
    still = env.action_spec().minimum + 0.5 * (env.action_spec().maximum
                                               - env.action_spec().minimum)
    short = envs.make("fabric_fold", time_limit=0.5)
    shot = filmstrip.capture(short, policy=lambda ts: still, seed=0, size=48)
    assert shot["steps"] == [0, None, None, None] and not shot["success"]
    assert (shot["frames"][1:] == filmstrip.MISSING_GREY).all()


def test_filmstrip_bad_input():
    with pytest.raises(TypeError, match="no phases"):
        filmstrip.capture(envs.make("lift"))
    env = envs.make("pick_place_color")
    with pytest.raises(ValueError, match="camera must be one of"):
        filmstrip.capture(env, camera="nope")
    with pytest.raises(ValueError, match="size"):
        filmstrip.capture(env, size=4096)


# ----------------------------------------------------------------------------- pretraining scenes


def test_pick_place_pretraining_scenes_vary_and_replay():
    env = envs.make("pick_place_color", obs="image")
    a = [env.pretraining_scene(np.random.default_rng(7)) for _ in range(2)]
    assert np.array_equal(a[0]["block_xyz"], a[1]["block_xyz"])  # a pure function of the rng
    rng = np.random.default_rng(0)
    scenes = [env.pretraining_scene(rng) for _ in range(30)]
    hues = [colorsys.rgb_to_hsv(*s["object_rgb"])[0] for s in scenes]
    assert max(hues) - min(hues) > 0.7  # the whole colour wheel, not two training colours
    block = np.array([s["block_xyz"] for s in scenes])
    assert block[:, :2].std(0).min() > 0.05 and (block[:, 2] > 0.05).any()  # some held
    assert env.render().shape == (84, 84, 3)
    rng = np.random.default_rng(1)
    for _ in range(20):  # a held block sits between the pads, at the grasp point
        s = env.pretraining_scene(rng)
        if s["block_xyz"][2] > pick_place_color.BLOCK_HALF[2] + 1e-6:
            eef = env.grippers[0].eef_pos(env.data)
            assert np.allclose(eef, s["block_xyz"], atol=1e-6)


def test_fabric_pretraining_scenes_fold_and_recolour():
    env = envs.make("fabric_fold", obs="image")
    rng = np.random.default_rng(0)
    scenes = [env.pretraining_scene(rng) for _ in range(20)]
    heights = [s["keypoints"][:, 2].max() for s in scenes]
    assert max(heights) > 0.05 and min(heights) < 0.01  # lifted and flat cloths
    assert all(s["keypoints"].shape == (8, 3) for s in scenes)
    env.pretraining_scene(rng)
    first = env.model.flex_rgba[0, :3].copy()
    env.pretraining_scene(rng)
    assert not np.allclose(first, env.model.flex_rgba[0, :3])
    assert env.render("robot1_eye_in_hand").shape == (84, 84, 3)
