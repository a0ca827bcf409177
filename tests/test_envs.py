"""Tests of envs.py: the observation format, the three benchmark suites, names, vector envs.

The default run builds one representative task per suite; ``-m slow`` adds the sweep over all
75 tasks of the paper.
"""

import math
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import envs  # noqa: E402

ALL_PAPER_TASKS = envs.TASKS["dmc"] + envs.TASKS["dmc_subtle"] + envs.TASKS["metaworld"]


def check_observation(obs, env, first):
    """Assert that ``obs`` has the documented keys, shapes and dtypes."""
    for key, (shape, dtype) in env.obs_space.items():
        assert obs[key].shape == shape and obs[key].dtype == dtype, key
    assert isinstance(obs["reward"], np.float32) and np.isfinite(obs["reward"])
    for flag in ("is_first", "is_last", "is_terminal"):
        assert isinstance(obs[flag], (bool, np.bool_)), flag
    assert bool(obs["is_first"]) == first
    if first:
        assert obs["reward"] == 0.0


def run_random(task, steps=3, seed=0, **kwargs):
    """Build ``task``, reset and take ``steps`` random actions, checking every observation."""
    env = envs.make_env(task, seed, **kwargs)
    try:
        obs = env.reset()
        check_observation(obs, env, first=True)
        rng = np.random.default_rng(seed)
        for _ in range(steps):
            obs = env.step(rng.uniform(-1, 1, env.action_dim))
            check_observation(obs, env, first=False)
        return obs
    finally:
        env.close()


# ----------------------------------------------------------------------------- names


def test_task_lists_have_the_papers_counts():
    """TASKS holds SPEC §10's 20 + 5 + 50 tasks (+ synthetic) and list_tasks prints them all."""
    assert {k: len(v) for k, v in envs.TASKS.items()} == {
        "dmc": 20, "dmc_subtle": 5, "metaworld": 50, "synthetic": 1}
    listing = envs.list_tasks()
    assert all(name in listing for names in envs.TASKS.values() for name in names)


def test_dmc_names_are_parsed_with_the_suite_list():
    """domain_task names split by dm_control's task list, not at the first underscore."""
    assert envs._parse_dmc_name("ball_in_cup_catch") == ("ball_in_cup", "catch")
    assert envs._parse_dmc_name("finger_turn_hard") == ("finger", "turn_hard")
    assert envs._parse_dmc_name("cartpole_balance_sparse") == ("cartpole", "balance_sparse")
    assert envs._parse_dmc_name("cartpole_two_poles") == ("cartpole", "two_poles")
    assert envs._parse_dmc_name("point_mass_easy") == ("point_mass", "easy")
    assert envs._parse_dmc_name("walker_fly") is None
    assert envs.check_task("hopper_stand") == "dmc"  # suite task outside the list works too


@pytest.mark.parametrize("typo, expected", [("walker_wlak", "walker_walk"),
                                            ("mw_button-press-topdwn", "mw_button-press-topdown"),
                                            ("reacher_subtel", "reacher_subtle")])
def test_unknown_task_gives_one_line_with_close_match(typo, expected):
    """A typo fails with one line naming the intended task and the listing command."""
    with pytest.raises(ValueError) as info:
        envs.make_env(typo, 0)
    message = str(info.value)
    assert "\n" not in message
    assert expected in message and "python train.py --list-tasks" in message


def test_bad_arguments_give_clear_errors():
    """Bad obs / action_repeat / action shape give one-line ValueErrors."""
    with pytest.raises(ValueError, match="obs must be"):
        envs.make_env("synthetic_dot", 0, obs="rgb")
    with pytest.raises(ValueError, match="action_repeat"):
        envs.make_env("synthetic_dot", 0, action_repeat=0)
    env = envs.make_env("synthetic_dot", 0)
    env.reset()
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        env.step(np.zeros(3))


# ----------------------------------------------------------------------------- synthetic


def test_synthetic_dot_shapes_and_episode_length():
    """synthetic_dot: 64×64 uint8 images, 50 agent steps, time limit → is_last only."""
    env = envs.make_env("synthetic_dot", 0)
    assert env.obs_space == {"image": ((64, 64, 3), np.dtype(np.uint8))} and env.action_dim == 2
    obs = env.reset()
    check_observation(obs, env, first=True)
    for step in range(1, 51):
        obs = env.step(np.zeros(2))
        check_observation(obs, env, first=False)
        assert bool(obs["is_last"]) == (step == 50)  # 100 frames at action repeat 2
        assert not obs["is_terminal"]  # a time limit is not a termination
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2))


def test_synthetic_dot_dynamics_and_reward_match_a_naive_reference():
    """Positions and summed rewards equal a scalar loop of the stated dynamics."""
    env = envs.make_env("synthetic_dot", 3, obs="state")
    assert env.obs_space == {"state": ((2,), np.dtype(np.float32))}
    position = env.reset()["state"].astype(np.float64)
    assert np.all(np.abs(position) <= 1)
    rng = np.random.default_rng(1)
    for _ in range(50):
        action = rng.uniform(-2, 2, 2)  # out-of-range actions are clipped
        expected_reward = 0.0
        for _ in range(2):
            for axis in range(2):
                moved = position[axis] + 0.1 * min(max(action[axis], -1.0), 1.0)
                position[axis] = min(max(moved, -1.0), 1.0)
            expected_reward -= math.sqrt(position[0] ** 2 + position[1] ** 2) / math.sqrt(2)
        obs = env.step(action)
        np.testing.assert_allclose(obs["state"], position, atol=1e-6)
        assert obs["reward"] == pytest.approx(expected_reward, abs=1e-5)
        assert -2.0 <= obs["reward"] <= 0.0  # per-frame reward in [-1, 0], two frames


def test_synthetic_dot_image_shows_target_at_centre_and_agent_at_p():
    """The red disc is drawn at p, the green target at the centre, on black."""
    pixels = envs.make_env("synthetic_dot", 5)
    state = envs.make_env("synthetic_dot", 5, obs="state")
    image, position = pixels.reset()["image"], state.reset()["state"]
    assert tuple(image[32, 32]) == (0, 255, 0) or tuple(image[32, 32]) == (255, 0, 0)
    red = np.argwhere((image[..., 0] == 255) & (image[..., 1] == 0))
    centre_row, centre_col = red.mean(axis=0)
    # Pixel centre (row, col) -> x = (col + .5) / 32 - 1, y = 1 - (row + .5) / 32.
    assert (centre_col + 0.5) / 32 - 1 == pytest.approx(position[0], abs=0.05)
    assert 1 - (centre_row + 0.5) / 32 == pytest.approx(position[1], abs=0.05)
    colours = {tuple(c) for c in np.unique(image.reshape(-1, 3), axis=0).tolist()}
    assert colours == {(0, 0, 0), (0, 255, 0), (255, 0, 0)}


def test_synthetic_dot_is_deterministic_given_the_seed():
    """Same seed → identical frames over two episodes; another seed differs."""
    def rollout(seed):
        """Frames of two 50-step episodes with a fixed action."""
        env = envs.make_env("synthetic_dot", seed)
        frames = [env.reset()["image"]]
        for _ in range(2):  # two episodes: the start positions come from the seeded generator
            for _ in range(50):
                frames.append(env.step(np.array([0.3, -0.7]))["image"])
            frames.append(env.reset()["image"])
        return np.stack(frames)

    np.testing.assert_array_equal(rollout(0), rollout(0))
    assert not np.array_equal(rollout(0), rollout(1))


# ----------------------------------------------------------------------------- one task per suite


@pytest.mark.parametrize("task, obs", [("walker_walk", "pixels"), ("walker_walk", "state"),
                                       ("quadruped_run", "pixels"), ("reacher_subtle", "pixels"),
                                       ("mw_reach", "pixels"), ("mw_reach", "state"),
                                       ("synthetic_dot", "pixels")])
def test_representative_task_per_suite(task, obs):
    """One task per suite constructs, resets and steps with the documented obs format."""
    obs_dict = run_random(task, obs=obs)
    if task.startswith("mw_"):
        assert isinstance(obs_dict["success"], (bool, np.bool_))


def test_dmc_state_is_all_observations_flattened_in_suite_order():
    """DMC state = the suite's observation arrays flattened in key order, float32."""
    env = envs.make_env("walker_walk", 0, obs="state")
    obs = env.reset()
    time_step_obs = env._env._task.get_observation(env.physics)
    expected = np.concatenate([np.ravel(v) for v in time_step_obs.values()]).astype(np.float32)
    assert list(time_step_obs) == ["orientations", "height", "velocity"]
    np.testing.assert_array_equal(obs["state"], expected)
    assert env.obs_space["state"] == ((24,), np.dtype(np.float32))


def test_dmc_cameras():
    """Camera 2 for quadruped, 3 for fish, 0 otherwise (SPEC §10.1, §10.2)."""
    assert envs.make_env("quadruped_walk", 0)._camera == 2
    assert envs.make_env("fish_swim", 0)._camera == 3
    assert envs.make_env("cheetah_run", 0)._camera == 0
    assert all(envs.make_env(name, 0)._camera == 0 for name in envs.TASKS["dmc_subtle"])


def test_kept_camera_renders_what_physics_render_does():
    """The env's one long-lived camera gives, step after step and across a reset, the image
    that dm_control's ``physics.render`` (a fresh camera per call) gives."""
    env = envs.make_env("quadruped_walk", 0)  # camera 2: the camera id must carry over
    rng = np.random.default_rng(0)
    for index in range(5):
        obs = env.reset() if index in (0, 4) else env.step(rng.uniform(-1, 1, env.action_dim))
        assert np.array_equal(obs["image"], env.physics.render(64, 64, camera_id=2)), index
    env.close()


def test_same_seed_gives_same_first_frame():
    """Same seed → same first frame for DMC and Meta-World; a different seed differs."""
    for task in ("walker_walk", "mw_reach"):
        first = [envs.make_env(task, seed).reset()["image"] for seed in (7, 7, 8)]
        np.testing.assert_array_equal(first[0], first[1])
        assert not np.array_equal(first[0], first[2]), task


def test_time_limit_sets_is_last_not_is_terminal():
    """DMC: 1000 frames = 500 agent steps; Meta-World: 500 sub-steps = 250 agent steps."""
    for task, limit in (("walker_walk", 500), ("mw_reach", 250)):
        env = envs.make_env(task, 0, obs="state")
        env.reset()
        rng = np.random.default_rng(0)
        for step in range(1, limit + 1):
            obs = env.step(rng.uniform(-1, 1, env.action_dim))
            assert bool(obs["is_last"]) == (step == limit), (task, step)
            assert not obs["is_terminal"]


def test_dmc_discount_zero_is_terminal_and_actions_map_onto_spec_bounds():
    """Standard DMC never terminates, so a terminal step is faked by wrapping the dm_env step:
    LAST with discount 0 must give is_terminal (and is_last), and stop the action repeat."""
    import dm_env

    env = envs.make_env("cartpole_balance", 0, obs="state")
    env.reset()
    inner_step, received = env._env.step, []

    def terminating_step(action):
        """Step the real env, then report a termination (discount 0)."""
        received.append(np.array(action))
        time_step = inner_step(action)
        return dm_env.termination(reward=1.0, observation=time_step.observation)

    env._env.step = terminating_step
    env._low, env._high = np.array([-3.0]), np.array([5.0])  # pretend spec bounds [-3, 5]
    obs = env.step(np.array([0.5]))
    assert obs["is_terminal"] and obs["is_last"] and obs["reward"] == 1.0
    assert len(received) == 1  # the repeat stopped at the episode end
    np.testing.assert_allclose(received[0], [-3.0 + (0.5 + 1) / 2 * 8.0])


def test_fast_render_switches_off_shadows_multisampling_reflections():
    """fast_render zeroes offsamples, shadows and reflectance, and changes the image."""
    env = envs.make_env("walker_walk", 0, fast_render=True)
    model = env.physics.model
    assert model.vis.quality.offsamples == 0
    assert not model.light_castshadow.any() and not model.mat_reflectance.any()
    fast = env.reset()["image"]
    slow = envs.make_env("walker_walk", 0).reset()["image"]
    assert fast.shape == slow.shape and not np.array_equal(fast, slow)


# ----------------------------------------------------------------------------- DMC-Subtle

PAPER_SUBTLE_SIZES = {  # paper §4 (DMC-Subtle): the shrunk sizes
    "ball_in_cup_catch_subtle": {("geom", "ball"): 0.002083, ("tendon", "string"): 0.00025},
    "cartpole_swingup_subtle": {("geom", "pole_1"): 0.00225},
    "finger_turn_subtle": {("site", "target"): 0.015},
    "point_mass_subtle": {("geom", "target"): 0.0025, ("geom", "pointmass"): 0.001667},
    "reacher_subtle": {("geom", "target"): 0.005},
}
ORIGINAL_TASK = {"ball_in_cup_catch_subtle": "ball_in_cup_catch",
                 "cartpole_swingup_subtle": "cartpole_swingup",
                 "finger_turn_subtle": "finger_turn_hard",
                 "point_mass_subtle": "point_mass_easy", "reacher_subtle": "reacher_hard"}


def model_size(physics, kind, name):
    """Radius (geom, site) or width (tendon) of a named element of the compiled model."""
    named = physics.named.model
    if kind == "tendon":
        return float(named.tendon_width[name])
    return float((named.geom_size if kind == "geom" else named.site_size)[name][0])


@pytest.mark.parametrize("task", envs.TASKS["dmc_subtle"])
def test_subtle_sizes_equal_the_papers_and_differ_from_original(task):
    """Subtle sizes equal the paper's (§4), are smaller than DMC's, and the task steps."""
    subtle, original = envs.make_env(task, 0), envs.make_env(ORIGINAL_TASK[task], 0)
    subtle.reset(), original.reset()  # reacher/finger write the target size at episode start
    for (kind, name), size in PAPER_SUBTLE_SIZES[task].items():
        assert model_size(subtle.physics, kind, name) == pytest.approx(size, rel=2e-4)
        assert model_size(original.physics, kind, name) > 1.9 * size
    run_random(task, steps=2)


# The edits written out by hand: (domain, [(tag, name or default class, attribute, value)]).
# Reacher and finger are not edited in the XML (their task sets the target size at reset).
REFERENCE_XML_EDITS = {
    "ball_in_cup_catch_subtle": ("ball_in_cup", [("geom", "ball", "size", "0.0020833333"),
                                                 ("spatial", "string", "width", "0.00025")]),
    "cartpole_swingup_subtle": ("cartpole", [("default-geom", "pole", "size", "0.00225")]),
    "point_mass_subtle": ("point_mass", [("geom", "target", "size", "0.0025"),
                                         ("geom", "pointmass", "size", "0.0016666667")]),
    "finger_turn_subtle": ("finger", []),
    "reacher_subtle": ("reacher", []),
}


def compile_reference(task):
    """MjModel of the domain's XML with REFERENCE_XML_EDITS applied, compiled by mujoco itself."""
    import importlib

    import mujoco
    from lxml import etree

    domain, edits = REFERENCE_XML_EDITS[task]
    xml, assets = importlib.import_module(f"dm_control.suite.{domain}").get_model_and_assets()
    root = etree.fromstring(xml)
    for tag, name, attribute, value in edits:
        if tag == "default-geom":
            [element] = root.xpath(f"//default[@class='{name}']/geom")
        else:
            [element] = root.xpath(f"//{tag}[@name='{name}']")
        element.attrib[attribute] = value
    return mujoco.MjModel.from_xml_string(etree.tostring(root).decode(), assets)


@pytest.mark.parametrize("task", envs.TASKS["dmc_subtle"])
def test_subtle_models_are_the_edited_xml_compiled_afresh(task):
    """Masses and inertias are those MuJoCo derives from the edited XML (not DMC's): the
    env's compiled model equals the hand-edited XML compiled here, before any episode."""
    env = envs.make_env(task, 0, obs="state")  # selects the GL backend before mujoco loads
    reference, model = compile_reference(task), env.physics.model
    for field in ("body_mass", "body_inertia", "geom_size"):
        np.testing.assert_allclose(getattr(model, field), getattr(reference, field),
                                   rtol=1e-6, atol=1e-12, err_msg=field)
    np.testing.assert_allclose(model.tendon_width, reference.tendon_width, rtol=1e-6)


def test_subtle_ball_is_the_density_defined_mass_of_the_small_sphere():
    """Ball-in-cup's ball has no explicit mass: density 1000 kg/m³ × (4/3)π(0.025/12)³ ≈
    3.79e-5 kg (DMC's ball: 0.0654 kg); the pole keeps its explicit 0.1 kg."""
    ball = envs.make_env("ball_in_cup_catch_subtle", 0, obs="state").physics.named.model
    assert float(ball.body_mass["ball"]) == pytest.approx(1000 * 4 / 3 * math.pi
                                                          * (0.025 / 12) ** 3, rel=1e-6)
    assert float(ball.body_mass["ball"]) == pytest.approx(3.79e-5, rel=1e-3)
    pole = envs.make_env("cartpole_swingup_subtle", 0, obs="state").physics.named.model
    assert float(pole.body_mass["pole_1"]) == pytest.approx(0.1)


def reward_at_offset(task, offset):
    """Reward of ``task`` with the target placed ``offset`` (x) from the effector, no control."""
    env = envs.make_env(task, 0, obs="state")
    env.reset()
    physics = env.physics
    effector = "finger" if task.startswith("reacher") else "pointmass"
    position = physics.named.data.geom_xpos[effector][:2] + np.array([offset, 0.0])
    physics.named.model.geom_pos["target", ["x", "y"]] = position
    physics.data.ctrl[:] = 0
    physics.forward()
    return env._env.task.get_reward(physics)


def test_subtle_sizes_change_the_success_tolerance():
    # Reacher: reward 1 inside target + finger radius (hard 0.025, subtle 0.015).
    """The shrunk sizes reach the tasks' reward tolerances, not only the images."""
    assert reward_at_offset("reacher_hard", 0.02) == pytest.approx(1.0)
    assert reward_at_offset("reacher_subtle", 0.02) < 1.0
    # Point mass: tolerance and margin are the target radius (easy 0.015, subtle 0.0025).
    assert reward_at_offset("point_mass_easy", 0.01) == pytest.approx(1.0)
    assert reward_at_offset("point_mass_subtle", 0.01) < 0.1
    # Finger: the tip must be inside the target site, whose radius the task reads each step.
    env = envs.make_env("finger_turn_subtle", 0, obs="state")
    env.reset()
    physics = env.physics
    assert physics.dist_to_target() == pytest.approx(
        np.linalg.norm(physics.to_target()) - 0.015)


# ----------------------------------------------------------------------------- Meta-World


def test_metaworld_rerandomises_goal_between_resets():
    """With the freeze flag off, each reset draws a new goal (part of the MT1 state)."""
    env = envs.make_env("mw_push", 0, obs="state")
    goals = [env.reset()["state"][36:39].copy() for _ in range(3)]  # goal is in the MT obs
    assert not np.allclose(goals[0], goals[1]) and not np.allclose(goals[1], goals[2])
    np.testing.assert_allclose(goals[-1], env._env._target_pos, atol=1e-6)


def test_metaworld_reports_success_with_scripted_policy():
    """Meta-World's scripted reach policy reaches success=True; success does not terminate."""
    from metaworld.policies import SawyerReachV3Policy

    env, policy = envs.make_env("mw_reach", 0, obs="state"), SawyerReachV3Policy()
    obs = env.reset()
    successes = []
    while not obs["is_last"]:
        obs = env.step(np.clip(policy.get_action(obs["state"].astype(np.float64)), -1, 1))
        successes.append(bool(obs["success"]))
    assert any(successes) and not obs["is_terminal"]  # success does not terminate


def test_metaworld_success_on_any_substep():
    """success is True when the env reported it on any sub-step of the action repeat."""
    env = envs.make_env("mw_reach", 0, obs="state")
    env.reset()
    inner_step, calls = env._env.step, []

    def step_with_success_on_first_substep(action):
        """Step the real env, reporting success only on the first call."""
        state, reward, terminated, truncated, info = inner_step(action)
        calls.append(1)
        return state, reward, terminated, truncated, dict(info, success=float(len(calls) == 1))

    env._env.step = step_with_success_on_first_substep
    assert env.step(np.zeros(4))["success"]  # set on sub-step 1 of 2 only
    assert len(calls) == 2 and not env.step(np.zeros(4))["success"]


def test_metaworld_frames_are_upright():
    """The corner2 view looks down on the wooden table top, which fills the lower part of an
    upright frame, while the upper part shows the grey backdrop and the red robot arm. So the
    share of wood-coloured pixels (brown: R > G > B, unlike grey or the red arm where G ≈ B)
    is large in the bottom rows and near zero in the top rows; an upside-down frame (the raw
    MuJoCo render, before the flip) shows the opposite."""

    def wood_share(rows):
        """Share of wood-brown pixels among ``rows``."""
        red, green, blue = (rows[..., channel].astype(int) for channel in range(3))
        return ((red - green > 15) & (green - blue > 6) & (red > 60)).mean()

    for task in ("mw_reach", "mw_drawer-open", "mw_window-close"):
        env = envs.make_env(task, 0)
        image = env.reset()["image"]
        assert wood_share(image[-16:]) > 0.4 and wood_share(image[:16]) < 0.1, task
        raw = env._env.render()  # unflipped frame of the same state
        np.testing.assert_array_equal(raw[::-1], image)
        assert wood_share(raw[:16]) > 0.4
        env.close()


# ----------------------------------------------------------------------------- rendering backend


def test_backend_respects_user_choice_and_reports_missing_packages(monkeypatch):
    """MUJOCO_GL kept when set; EGL → OSMesa fallback; else one line naming the packages."""
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert envs._select_gl_backend() is None and os.environ["MUJOCO_GL"] == "osmesa"
    monkeypatch.delenv("MUJOCO_GL")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(envs, "_egl_works", lambda: False)
    monkeypatch.setattr(envs, "_osmesa_works", lambda: True)
    monkeypatch.delenv("PYOPENGL_PLATFORM", raising=False)
    assert envs._select_gl_backend() is None and os.environ["MUJOCO_GL"] == "osmesa"
    monkeypatch.delenv("MUJOCO_GL")
    monkeypatch.setattr(envs, "_osmesa_works", lambda: False)
    message = envs._select_gl_backend()
    assert os.environ["MUJOCO_GL"] == "disable"  # state-based tasks still run
    assert "\n" not in message and "libegl1 libgl1" in message and "libosmesa6" in message
    # The first render raises that message.
    monkeypatch.setattr(envs, "_GL_ERROR", message)
    env = envs.make_env("walker_walk", 0)
    with pytest.raises(RuntimeError, match="libosmesa6"):
        env.reset()
    envs.make_env("walker_walk", 0, obs="state").reset()  # no rendering needed


def test_egl_probe_runs():
    """The ctypes backend probes run and return booleans on this machine."""
    assert isinstance(envs._egl_works(), bool) and isinstance(envs._osmesa_works(), bool)


# ----------------------------------------------------------------------------- vector envs


@pytest.mark.parametrize("num_envs", [1, 2])
def test_vector_env_autoreset_matches_single_env_reference(num_envs):
    """After is_last, the next step returns the reset observation (is_first, reward 0) and
    ignores the action; env i behaves exactly like make_env(task, seed + i)."""
    vec = envs.VectorEnv("synthetic_dot", 10, num_envs)
    singles = [envs.make_env("synthetic_dot", 10 + i) for i in range(num_envs)]
    try:
        assert vec.num_envs == num_envs and vec.action_dim == 2
        assert vec.obs_space == {"image": ((64, 64, 3), np.dtype(np.uint8))}
        obs = vec.reset()
        expected = [env.reset() for env in singles]
        rng = np.random.default_rng(0)
        for step in range(1, 104):  # two episodes of 50 steps, each followed by a reset step
            actions = rng.uniform(-1, 1, (num_envs, 2)).astype(np.float32)
            obs = vec.step(actions)
            for index, env in enumerate(singles):
                if expected[index]["is_last"]:
                    expected[index] = env.reset()  # the action of this step is ignored
                else:
                    expected[index] = env.step(actions[index])
                for key, value in expected[index].items():
                    np.testing.assert_array_equal(obs[key][index], value, err_msg=key)
            assert obs["image"].shape == (num_envs, 64, 64, 3)
            assert obs["reward"].dtype == np.float32 and obs["is_first"].dtype == np.bool_
            assert bool(obs["is_last"][0]) == (step in (50, 101))
            assert bool(obs["is_first"][0]) == (step in (51, 102))
            if step in (51, 102):
                assert (obs["reward"] == 0).all()
        assert obs["reward"][0] != 0  # step 103 is an ordinary step again
    finally:
        vec.close()
    with pytest.raises(ValueError, match="actions must have shape"):
        envs.VectorEnv("synthetic_dot", 0, 1).step(np.zeros((2, 2)))


@pytest.mark.slow
def test_vector_env_metaworld_has_success_key():
    """A 2-process Meta-World VectorEnv stacks state and success."""
    vec = envs.VectorEnv("mw_reach", 0, 2, obs="state")
    try:
        obs = vec.reset()
        obs = vec.step(np.zeros((2, 4)))
        assert obs["success"].shape == (2,) and obs["state"].shape == (2, 39)
    finally:
        vec.close()


# ----------------------------------------------------------------------------- full sweep


@pytest.mark.slow
@pytest.mark.parametrize("task", ALL_PAPER_TASKS)
def test_every_paper_task_constructs_resets_and_steps(task):
    """Each of the 75 paper tasks builds, resets and steps with random actions."""
    run_random(task, steps=3)
