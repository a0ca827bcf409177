r"""Tests of envs.py: task names, the observation format, DMC and DMC-Subtle (paper §4).

The default run builds one representative task per suite; ``-m slow`` adds the sweep over all
75 tasks of the paper. Meta-World, the synthetic task, rendering backends and vector envs have
their own test files.
"""

import math
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import envs  # noqa: E402
from suites import dmc  # noqa: E402

ALL_PAPER_TASKS = envs.TASKS["dmc"] + envs.TASKS["dmc_subtle"] + envs.TASKS["metaworld"]


def check_observation(obs, env, first):
    """Assert that ``obs`` has the documented keys, shapes and dtypes."""
    for key, (shape, dtype) in env.obs_space.items():
        assert obs[key].shape == shape and obs[key].dtype == dtype, key
    assert isinstance(obs["reward"], np.float32) and np.isfinite(obs["reward"])
    assert set(env.flags) | set(env.log_keys) == set(obs) - set(env.obs_space) - {"reward"}
    assert all(isinstance(obs[key], np.float32) for key in env.log_keys)
    for flag in env.flags:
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
            action = (np.eye(env.action_dim)[rng.integers(env.action_dim)] if env.discrete
                      else rng.uniform(-1, 1, env.action_dim))
            obs = env.step(action)
            check_observation(obs, env, first=False)
        return obs
    finally:
        env.close()


# ----------------------------------------------------------------------------- names


def test_task_lists_have_the_papers_counts():
    """TASKS holds the paper's 20 + 5 + 50 tasks (§4), the Distracting Control Suite's 20, the
    official code's discrete suites (Atari 100k's 26 games, Crafter, Memory Maze's 4 mazes) and the
    two synthetic tasks; list_tasks prints them all."""
    assert {k: len(v) for k, v in envs.TASKS.items()} == {
        "dmc": 20, "dmc_subtle": 5, "metaworld": 50, "distracting": 20, "atari": 26, "crafter": 1,
        "memorymaze": 4, "synthetic": 2}
    listing = envs.list_tasks()
    assert all(name in listing for names in envs.TASKS.values() for name in names)


def test_dmc_names_are_parsed_with_the_suite_list():
    """domain_task names split by dm_control's task list, not at the first underscore."""
    assert dmc.parse_name("ball_in_cup_catch") == ("ball_in_cup", "catch")
    assert dmc.parse_name("finger_turn_hard") == ("finger", "turn_hard")
    assert dmc.parse_name("cartpole_balance_sparse") == ("cartpole", "balance_sparse")
    assert dmc.parse_name("cartpole_two_poles") == ("cartpole", "two_poles")
    assert dmc.parse_name("point_mass_easy") == ("point_mass", "easy")
    assert dmc.parse_name("walker_fly") is None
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


@pytest.mark.parametrize("task, suite", [("atari_pong", "atari"), ("crafter_reward", "crafter"),
                                         ("memorymaze_9x9", "memorymaze")])
def test_default_action_repeat_is_the_suites_protocol(monkeypatch, task, suite):
    """``make_env`` without ``action_repeat`` builds an optional suite's env at its protocol's
    repeat (train.py's SUITE_SETTINGS: 4 for Atari, 1 for Crafter), not DMC's 2; an explicit
    value is passed through. The suites' packages are not needed: their ``make`` is replaced."""
    import train
    module = {"atari": envs.atari, "crafter": envs.crafter, "memorymaze": envs.memory_maze}[suite]
    calls = []
    monkeypatch.setattr(module, "missing_extra", lambda: None)
    monkeypatch.setattr(module, "make", lambda task, **kwargs: calls.append(kwargs["action_repeat"]))
    envs.make_env(task, 0)
    envs.make_env(task, 0, action_repeat=3)
    assert calls == [train.SUITE_SETTINGS[suite]["action_repeat"], 3]
    assert module.ACTION_REPEAT == train.SUITE_SETTINGS[suite]["action_repeat"]


# ----------------------------------------------------------------------------- one task per suite


@pytest.mark.parametrize("task, obs", [("walker_walk", "pixels"), ("walker_walk", "state"),
                                       ("quadruped_run", "pixels"), ("reacher_subtle", "pixels"),
                                       ("mw_reach", "pixels"), ("mw_reach", "state"),
                                       ("synthetic_dot", "pixels"), ("synthetic_dot_discrete", "pixels")])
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
    """Camera 2 for quadruped, 3 for fish, 0 otherwise (DMC-Subtle too)."""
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


def test_shadow_size_sets_the_shadow_map_and_keeps_the_images():
    """shadow_size sets MuJoCo's shadow map before the first render (0 keeps dm_control's 2048²),
    and the cpu recipe's 1024² changes a negligible share of the agent's pixel values: over
    walker states that fill the frame differently, fewer than 0.5 % differ by more than 2 of 255
    levels (tools/render_check.py measured 0.07 % on 300 states), where --fast-render changes
    tens of percent."""
    from tools import render_check

    assert envs.make_env("walker_stand", 0).physics.model.vis.quality.shadowsize == 2048
    small = envs.make_env("walker_stand", 0, shadow_size=1024)
    assert small.physics.model.vis.quality.shadowsize == 1024
    small.close()
    result = render_check.check_task("walker_stand", {"shadow1024": {"shadow_size": 1024},
                                                      "fast": {"fast_render": True}}, states=12, size=64, seed=0)
    assert 0 < result["shadow1024"]["share_over_2"] < 0.005
    assert result["fast"]["share_over_2"] > 0.05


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


# ----------------------------------------------------------------------------- full sweep


@pytest.mark.slow
@pytest.mark.parametrize("task", ALL_PAPER_TASKS)
def test_every_paper_task_constructs_resets_and_steps(task):
    """Each of the 75 paper tasks builds, resets and steps with random actions."""
    run_random(task, steps=3)


# ----------------------------------------------------------------------------- larger renders (videos)
def area_downsample(image, factor):
    height, width = image.shape[0] // factor, image.shape[1] // factor
    return image.reshape(height, factor, width, factor, 3).astype(np.float64).mean((1, 3))


@pytest.mark.parametrize("task, size", [("walker_walk", 256), ("quadruped_walk", 128), ("reacher_subtle", 256),
                                        ("mw_reach", 256), ("synthetic_dot", 256)])
def test_render_draws_the_observed_state_larger(task, size):
    """``render(size)`` shows the state of the last observation from the agent's camera: averaged
    back down to 64 × 64 it is within a few grey levels of the observation, closer than the same
    render flipped upside down or a render of a later state."""
    env = envs.make_env(task, 0)
    rng = np.random.default_rng(0)
    obs = env.reset()
    for _ in range(5):
        obs = env.step(rng.uniform(-1, 1, env.action_dim))
    big = env.render(size)
    assert big.shape == (size, size, 3) and big.dtype == np.uint8
    small = obs["image"].astype(np.float64)
    error = np.abs(area_downsample(big, size // 64) - small).mean()
    flipped = np.abs(area_downsample(big[::-1], size // 64) - small).mean()
    for _ in range(20):
        env.step(rng.uniform(-1, 1, env.action_dim))
    later = np.abs(area_downsample(env.render(size), size // 64) - small).mean()
    assert error < 3.0 and error < flipped / 3 and error < later / 2, (error, flipped, later)
    env.close()


def test_vector_env_renders_every_env():
    """``VectorEnv.render`` gathers each worker's render: env i's equals a single env seeded seed + i."""
    vec = envs.VectorEnv("synthetic_dot", 5, 2)
    vec.reset()
    views = vec.render(96)
    vec.close()
    assert views.shape == (2, 96, 96, 3)
    for index in range(2):
        single = envs.make_env("synthetic_dot", 5 + index)
        single.reset()
        assert np.array_equal(views[index], single.render(96))
