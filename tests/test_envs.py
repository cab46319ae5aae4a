"""Smoke tests over every registered task, plus task-specific physics checks."""

import numpy as np
import pytest

from paper_repro.robot import envs

EXPERT_SEEDS = (0, 1, 2, 3, 4)


def _mid_action(env):
    spec = env.action_spec()
    a = (spec.minimum + spec.maximum) / 2
    a[2::5] = spec.maximum[2::5] * 0.6  # stay well above the table
    return a.astype(np.float32)


def _rollout(env, seed, n_steps=None):
    ts = env.reset(seed=seed)
    expert = envs.scripted_expert(env, seed=[seed, 1])
    steps = 0
    while not ts.last() and (n_steps is None or steps < n_steps):
        ts = env.step(expert(ts))
        steps += 1
    return ts


def test_unknown_task_lists_known():
    with pytest.raises(ValueError, match="known tasks: .*lift"):
        envs.make("no_such_task")


def test_unknown_knob_and_obs_mode():
    with pytest.raises(ValueError, match="known knobs"):
        envs.make("lift", not_a_knob=1.0)
    with pytest.raises(ValueError, match="obs must be one of"):
        envs.make("lift", obs="depth")


def test_seed_ranges_are_disjoint():
    assert envs.DEMO_SEED_OFFSET < envs.EVAL_SEED_OFFSET


@pytest.mark.parametrize("task", envs.TASKS)
def test_task_smoke(task):
    env = envs.make(task, seed=0)
    ts = env.reset()
    assert ts.first()
    spec = env.observation_spec()
    assert set(spec) == set(ts.observation)
    for _ in range(3):
        ts = env.step(_mid_action(env))
        for key, s in spec.items():
            s.validate(ts.observation[key])
            assert ts.observation[key].dtype == np.float32
        assert ts.reward in (0.0, 1.0)
    assert isinstance(env.is_success(), bool)
    a_spec = env.action_spec()
    assert a_spec.shape == (5 * len(env.grippers),) and a_spec.dtype == np.float32
    assert "robot0_eef_pos" in spec and spec["robot0_eef_quat"].shape == (4,)
    assert spec["robot0_gripper_qpos"].shape == (2,)


@pytest.mark.parametrize("task", envs.TASKS)
def test_image_observations(task):
    env = envs.make(task, seed=0, obs="image")
    ts = env.reset()
    spec = env.observation_spec()
    images = [k for k in ts.observation if k.endswith("_image")]
    assert "agentview_image" in images and "robot0_eye_in_hand_image" in images
    for key in images:
        img = ts.observation[key]
        assert img.shape == (84, 84, 3) and img.dtype == np.uint8
        assert img.std() > 5  # not a blank frame
        spec[key].validate(img)
    ts = env.step(_mid_action(env))
    assert ts.observation["agentview_image"].shape == (84, 84, 3)
    env.close()


@pytest.mark.parametrize("task", envs.TASKS)
def test_deterministic_reset(task):
    a, b = envs.make(task, seed=7), envs.make(task, seed=7)
    obs_a, obs_b = a.reset().observation, b.reset().observation
    for key in obs_a:
        np.testing.assert_array_equal(obs_a[key], obs_b[key])
    np.testing.assert_array_equal(a.reset(seed=3).observation["object"],
                                  b.reset(seed=3).observation["object"])
    assert not np.array_equal(a.reset(seed=4).observation["object"],
                              b.reset(seed=5).observation["object"])


@pytest.mark.parametrize("task", envs.TASKS)
def test_state_round_trip(task):
    env = envs.make(task, seed=0)
    _rollout(env, seed=0, n_steps=15)
    state = env.get_state()
    assert state.dtype == np.float64 and state.ndim == 1
    actions = [_mid_action(env) for _ in range(5)]
    steps = [env.step(a) for a in actions]
    assert not any(ts.last() for ts in steps)  # no auto-reset inside the compared window
    after = [ts.observation for ts in steps]
    other = envs.make(task, seed=99)
    other.reset()
    other.set_state(state)
    np.testing.assert_array_equal(other.get_state(), state)
    for a, ref in zip(actions, after, strict=True):
        obs = other.step(a).observation
        for key in ref:
            np.testing.assert_array_equal(obs[key], ref[key])


@pytest.mark.parametrize("task", envs.TASKS)
def test_expert_succeeds(task):
    env = envs.make(task)
    for seed in EXPERT_SEEDS:
        ts = _rollout(env, seed)
        assert ts.last()
        assert env.is_success(), f"{task}: expert failed on seed {seed}"
        assert ts.reward == 1.0


@pytest.mark.parametrize("task", envs.TASKS)
def test_time_limit_truncates(task):
    env = envs.make(task, seed=0, time_limit=0.5)
    ts = env.reset()
    for _ in range(10):
        ts = env.step(_mid_action(env))
    assert ts.last() and ts.discount == 1.0 and not env.is_success()


@pytest.mark.parametrize("task", envs.TASKS)
def test_bad_actions_raise(task):
    env = envs.make(task, seed=0)
    env.reset()
    good = _mid_action(env)
    bad_nan = good.copy()
    bad_nan[0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        env.step(bad_nan)
    with pytest.raises(ValueError, match=r"shape \(\d+,\)"):
        env.step(good[:-1])
    with pytest.raises(ValueError, match="dtype"):
        env.step(good.astype(np.int64))
    clipped = good.copy()
    clipped[0] = 1e3  # out of bounds: clipped, not an error
    env.step(clipped)


@pytest.mark.parametrize(("offset", "succeeds"), [(0.0, True), (0.003, False)])
@pytest.mark.parametrize("direction", [0.0, np.pi / 2])
def test_square_clearance_punishes_error(offset, succeeds, direction):
    """A nut released just above the peg drops on only when centred to within ~1 mm."""
    import mujoco

    from paper_repro.robot.envs import geometry, square

    env = envs.make("square", seed=0)
    env.reset()
    xy = np.add(square.PEG_POS, offset * np.array([np.cos(direction), np.sin(direction)]))
    z = env.knobs.peg_height + square.NUT_HALF_HEIGHT + 0.003
    geometry.set_free_pose(env.model, env.data, "nut", (*xy, z), yaw=np.pi / 2)
    mujoco.mj_forward(env.model, env.data)
    away = np.array([-0.25, 0.25, 0.3, 0.0, 0.0], np.float32)  # gripper out of the way
    for _ in range(40):
        if env.step(away).last():
            break
    assert env.is_success() == succeeds


def test_transport_needs_both_grippers():
    """robot1 cannot reach the bar's start, robot0 cannot get the bar's centre into the bin."""
    from paper_repro.robot.envs import scene, transport

    spec = envs.make("transport").action_spec()
    reach = scene.PALM_HALF[1]  # farthest any part of a gripper sticks out from its eef
    assert spec.minimum[6] - reach > max(transport.BAR_Y_RANGE) + transport.BAR_HALF[0]
    bin_start = transport.BIN_POS[1] - transport.BIN_HALF[1]
    assert spec.maximum[1] + transport.BAR_HALF[0] < bin_start  # even holding the bar's end


def test_lift_expert_is_multimodal():
    """The expert grasps across either face axis: wrist-vs-cube yaw (mod pi) takes two values."""
    from paper_repro.robot.envs import geometry

    env = envs.make("lift")
    modes = set()
    for seed in range(8):
        ts = env.reset(seed=seed)
        cube_yaw = geometry.quat_to_yaw(env.cube_pose()[3:])
        expert = envs.scripted_expert(env, seed=[seed, 1])
        while not ts.last():
            action = expert(ts)
            if action[4] > 0.5:  # first closing command: the grasp yaw is set
                break
            ts = env.step(action)
        rel = (action[3] - cube_yaw) % np.pi
        modes.add(int(round(rel / (np.pi / 2))) % 2)
    assert modes == {0, 1}


def test_can_upside_down_with_a_drifted_quaternion_is_a_failure_not_a_crash():
    # a can lying upside down whose quaternion drifted past unit norm: 1 - 2 (x^2 + y^2) < -1
    env = envs.make("can")
    env.reset(seed=0)
    adr = env.model.joint("can").qposadr[0]
    env.data.qpos[adr + 3: adr + 7] = (0.0, 1.0 + 1e-7, 0.0, 0.0)
    assert env.is_success() is False
    env.close()


def test_binary_grip_never_half_closes_the_fingers():
    """With ``binary_grip`` a command under 0.5 keeps the fingers open, 0.5 and above closes
    them fully; without it the finger target moves linearly with the command."""
    from paper_repro.robot.envs import scene

    for binary, grip, expected in ((True, 0.45, scene.FINGER_OPEN),
                                   (True, 0.5, scene.FINGER_CLOSED),
                                   (False, 0.5, (scene.FINGER_OPEN + scene.FINGER_CLOSED) / 2)):
        env = envs.make("transport", binary_grip=binary)
        ctrl = env.grippers[0].ctrl(np.array([0, 0, 0.2, 0, grip]), 0.05)
        assert ctrl[4] == pytest.approx(expected)


@pytest.mark.parametrize("task", ["lift", "can", "square", "transport"])
def test_velocity_limits_clamp_the_servo_targets(task):
    """``max_speed`` / ``max_yaw_rate``: from the last targets (the reset pose) the position
    target moves ``max_speed * dt`` along the line to the command, the yaw target
    ``max_yaw_rate * dt``; a command within reach, or no limit, is taken as it is."""
    limited = envs.make(task, max_speed=1.0, max_yaw_rate=2.0)
    free = envs.make(task)
    for env in (limited, free):
        env.reset(seed=3)
    g, dt = limited.grippers[0], 0.05
    last = limited.data.ctrl[g.act].copy()  # joint targets: eef - home, yaw, fingers
    far = np.array([*(g.home + last[:3] + [0.3, -0.4, 0.0]), last[3] - 1.0, 0.0])
    ctrl = g.ctrl(far, dt)
    assert ctrl[:3] - last[:3] == pytest.approx(np.array([0.3, -0.4, 0.0]) / 0.5 * 1.0 * dt)
    assert ctrl[3] - last[3] == pytest.approx(-2.0 * dt)
    near = np.array([*(g.home + last[:3] + [0.01, 0.0, -0.02]), last[3] + 0.05, 0.0])
    assert g.ctrl(near, dt)[:4] == pytest.approx(near[:4] - [*g.home, 0.0])
    assert free.grippers[0].ctrl(far, dt)[:4] == pytest.approx(far[:4] - [*g.home, 0.0])
    with pytest.raises(ValueError, match="max_speed"):
        envs.make(task, max_speed=0.0)


def test_grip_force_scales_the_finger_servo():
    from paper_repro.robot.envs import scene

    base, strong = envs.make("square"), envs.make("square", grip_force=3 * scene.FINGER_FORCE)
    a = base.model.actuator("robot0_left_finger").id
    weak, firm = base.model, strong.model
    assert firm.actuator_gainprm[a, 0] == pytest.approx(3 * weak.actuator_gainprm[a, 0])
    assert firm.actuator_forcerange[a] == pytest.approx(3 * weak.actuator_forcerange[a])
    with pytest.raises(ValueError, match="grip_force"):
        envs.make("square", grip_force=-1.0)


def test_square_chamfer_is_a_frustum_on_the_peg():
    import mujoco

    sharp, chamfered = envs.make("square", chamfer=0.0), envs.make("square", chamfer=0.005)
    assert "peg_tip" not in [sharp.model.geom(i).name for i in range(sharp.model.ngeom)]
    tip = chamfered.model.geom("peg_tip")
    assert tip.type[0] == mujoco.mjtGeom.mjGEOM_MESH
    half = sorted(chamfered.model.geom_aabb[tip.id][3:])  # the tip's box (principal axes)
    assert half == pytest.approx([0.0025, chamfered.knobs.peg_half, chamfered.knobs.peg_half])
    mujoco.mj_forward(chamfered.model, chamfered.data)
    z = chamfered.data.geom_xpos[tip.id][2]  # its centroid: between the cut and the top
    assert chamfered.knobs.peg_height - 0.005 < z < chamfered.knobs.peg_height
    with pytest.raises(ValueError, match="chamfer"):
        envs.make("square", chamfer=0.02)


def test_square_handle_taller_than_the_nut_stands_on_the_nut_bottom():
    env = envs.make("square", handle_half_height=0.02)
    env.reset(seed=0)
    for _ in range(10):
        env.step(np.array([-0.25, 0.25, 0.3, 0.0, 0.0], np.float32))
    tilt = 1 - 2 * np.sum(env.nut_pose()[4:6] ** 2)  # cos of the nut axis to +z
    assert tilt > 0.999  # lies flat


@pytest.mark.parametrize("task", ("lift", "can", "square", "transport", "fabric_fold"))
def test_the_calibrated_experts_stay_at_least_95_percent_successful(task):
    """On 20 unseen episode seeds (outside the demo, test and calibration episodes) at the
    ``full`` profile's knobs: the calibration never made a task its expert cannot solve."""
    from paper_repro.experiments import profiles

    env = envs.make(task, **profiles.PROFILES["full"].knobs_of(task))
    seeds = [envs.CALIBRATION_SEED_OFFSET + 500_000 + i for i in range(20)]
    assert sum(_rollout(env, s) is not None and env.is_success() for s in seeds) >= 19


def test_rate_limited_binary_grip_moves_the_target_step_by_step_and_replays_exactly():
    """``grip_steps = n``: the finger target travels open <-> closed in n control steps, from
    the last target stored in the physics state, so a restored state replays exactly."""
    from paper_repro.robot.envs import scene

    env = envs.make("transport", binary_grip=True, grip_steps=4)
    ts = env.reset(seed=0)
    a = np.array([*env.grippers[0].pose(env.data), 1.0,
                  *env.grippers[1].pose(env.data), 0.0], np.float32)
    rate = (scene.FINGER_OPEN - scene.FINGER_CLOSED) / 4
    targets = []
    for _ in range(5):
        ts = env.step(a)
        targets.append(env.data.ctrl[env.grippers[0].act[4]])
    assert targets == pytest.approx([scene.FINGER_OPEN - rate * k for k in (1, 2, 3, 4, 4)])
    assert env.data.ctrl[env.grippers[1].act[4]] == pytest.approx(scene.FINGER_OPEN)
    state = env.get_state()
    a[4] = 0.2  # open again: one step back
    ref = env.step(a).observation
    other = envs.make("transport", binary_grip=True, grip_steps=4)
    other.reset(seed=3)
    other.set_state(state)
    for key, value in other.step(a).observation.items():
        np.testing.assert_array_equal(value, ref[key])
    assert other.data.ctrl[other.grippers[0].act[4]] == pytest.approx(scene.FINGER_CLOSED + rate)
    assert not ts.last()


def test_square_place_modes_keeps_the_orientations_needing_the_least_wrist_turn():
    """``place_modes=1``: from the same grasp (same episode seed) the expert turns the nut
    to the reachable fitting orientation needing the least wrist turn, never further than
    with the default four modes and, over the episodes, less. A bad count is refused."""
    from paper_repro.robot.envs import geometry

    turns = {}
    for modes in (1, 4):
        env = envs.make("square", place_modes=modes)
        turns[modes] = []
        for seed in range(8):
            env.reset(seed=seed)
            start = env.nut_planar()[2]
            _rollout(env, seed)
            assert env.is_success()
            turns[modes].append(abs(geometry.wrap_angle(env.nut_planar()[2] - start)))
    assert all(t1 <= t4 + 0.02 for t1, t4 in zip(turns[1], turns[4], strict=True))
    assert sum(turns[1]) < sum(turns[4]) - 0.5
    for bad in (0, 5, True):
        with pytest.raises(ValueError, match="place_modes"):
            envs.make("square", place_modes=bad)


@pytest.mark.parametrize("task", envs.TASKS)
def test_every_task_takes_the_gripper_knobs(task):
    """``scene.GripperKnobs`` reach every gripper of every task (one home for the gripper)."""
    env = envs.make(task, binary_grip=True, grip_steps=4)
    assert env.grippers and all(g.spec.binary_grip and g.spec.grip_steps == 4
                                for g in env.grippers)


def test_headless_rendering_whatever_imports_mujoco_first():
    """``provenance.collect()`` imports mujoco before ``paper_repro.robot.envs`` does; rendering
    must still work without a display (the package sets MUJOCO_GL=egl on import)."""
    import os
    import subprocess
    import sys

    code = ("from paper_repro.core import provenance\n"
            "from paper_repro.robot import pretrain\n"
            "provenance.collect()\n"
            "img, _, _ = pretrain.render_scenes('lift', 1, seed=0)\n"
            "print(img.shape)\n")
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "(1, 1," in out.stdout
