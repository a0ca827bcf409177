"""train.py: the Config and its flags, bad input, the dry run, a short run's outputs, and the
end-to-end learning test on the synthetic pixel task (no MuJoCo)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import train

ROOT = Path(__file__).resolve().parents[1]


def run_cli(*args, timeout=300):
    """Run ``python train.py ARGS`` in a subprocess; returns the CompletedProcess."""
    env = {**os.environ, "OMP_NUM_THREADS": "2"}
    return subprocess.run([sys.executable, "train.py", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout, env=env)


# ------------------------------------------------------------------------------ config
def test_flags_are_generated_from_every_config_field():
    parser_flags = run_cli("--help").stdout
    for field in train.Config.__dataclass_fields__:
        assert "--" + field.replace("_", "-") in parser_flags


def test_size_preset_then_explicit_flags():
    cfg = train.parse_args(["--size", "debug", "--units", "48", "--steps", "1e4"])
    assert cfg.deter == train.SIZES["debug"]["deter"]  # from the preset
    assert cfg.units == 48  # explicit flag wins over the preset
    assert cfg.steps == 10_000 and isinstance(cfg.steps, int)
    assert train.parse_args([]).deter == 2048  # the default is the official 12M model
    with pytest.raises(dataclasses_frozen_error()):
        cfg.steps = 5  # frozen


def test_keep_freed_memory_is_on_by_default_and_applies_on_glibc():
    """The glibc allocator setting (docs/speed.md): on unless --no-keep-freed-memory."""
    import platform
    assert train.parse_args([]).keep_freed_memory is True
    assert train.parse_args(["--no-keep-freed-memory"]).keep_freed_memory is False
    if platform.libc_ver()[0] == "glibc":
        from infra.memory import keep_freed_memory
        assert keep_freed_memory() is True  # mallopt accepted both settings


def dataclasses_frozen_error():
    import dataclasses
    return dataclasses.FrozenInstanceError


@pytest.mark.parametrize("args, message", [
    (["--task", "walker_wlak"], "walker_walk"),
    (["--steps", "0"], "--steps must be a positive integer"),
    (["--batch-size", "1", "--batch-length", "1"], "at least 2"),
    (["--device", "cuda:0"] if not torch.cuda.is_available() else ["--device", "tpu"], "--device"),
])
def test_bad_input_is_one_clear_line(tmp_path, args, message):
    marker = tmp_path / "keep.txt"
    marker.write_text("earlier results")
    result = run_cli("--size", "debug", "--logdir", str(tmp_path), *args, timeout=120)
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    error_lines = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(error_lines) == 1 and message in error_lines[0], result.stderr
    assert marker.read_text() == "earlier results"  # nothing in the logdir was touched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.txt"]


def test_non_integer_steps_rejected_by_argparse():
    result = run_cli("--steps", "2.5")
    assert result.returncode == 2 and "expects an integer" in result.stderr


def test_list_tasks_prints_every_suite():
    result = run_cli("--list-tasks", timeout=60)
    assert result.returncode == 0
    for name in ("walker_walk", "reacher_subtle", "mw_button-press-topdown", "synthetic_dot"):
        assert name in result.stdout


# ------------------------------------------------------------------------------ dry run
def test_dry_run_smoke_synthetic():
    result = run_cli("--task", "synthetic_dot", "--size", "debug", "--dry-run")
    assert result.returncode == 0, result.stderr
    assert "update time" in result.stderr and "parameters:" in result.stderr


def test_dry_run_smoke_walker_renders():
    """The README's first command, at the debug size: MuJoCo renders headless here."""
    result = run_cli("--task", "walker_walk", "--size", "debug", "--dry-run")
    assert result.returncode == 0, result.stderr
    assert "rendered one observation: image (64, 64, 3)" in result.stderr
    assert "update time" in result.stderr


# ------------------------------------------------------------------------------ short run
def small_config(logdir, **overrides):
    base = dict(task="synthetic_dot", size="debug", steps=800, envs=2, batch_size=4, batch_length=8,
                train_ratio=8, eval_every=400, eval_episodes=2, log_every=200, replay_capacity=4000,
                logdir=str(logdir), **train.SIZES["debug"])
    return train.Config(**{**base, **overrides})


def test_short_run_writes_config_metrics_and_checkpoint(tmp_path):
    # Replay in host memory: the path a CUDA run takes with --no-replay-on-device (batches copied).
    cfg = small_config(tmp_path, replay_on_device=False)
    result = train.main(cfg)
    assert json.loads((tmp_path / "config.json").read_text())["task"] == "synthetic_dot"
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    evals = [r for r in records if "eval/return" in r]
    assert [r["step"] for r in evals] == [0, 400, 800]  # at frame 0, every eval_every, at the end
    train_logs = [r for r in records if "train/loss/total" in r]
    assert train_logs and all(np.isfinite(r["train/loss/total"]) for r in train_logs)
    assert "train/wm/r2/effective_rank" in train_logs[0]  # the collapse monitor is logged
    assert "train/wm/feature_rank" in train_logs[0]  # and the rank of f_t, every agent's
    # The env's log_* statistics: each training episode's at its end, their mean in every evaluation.
    episodes = [r for r in records if "episode/return" in r]
    assert episodes and all(0 <= r["episode/log_on_target"] <= 50 for r in episodes)
    assert all("eval/log_on_target" in r for r in evals)
    # Frames per update: B·T·repeat/train_ratio = 4·8·2/8 = 8, started after 66 iterations.
    updates = train_logs[-1]["opt/updates"]
    assert 0 < updates <= 800 / 8
    checkpoint = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    assert checkpoint["counters"]["step"] == 800
    assert set(checkpoint) >= {"agent", "optimizer", "counters", "config"}
    assert "behavior.slow_critic.net.0.0.weight" in checkpoint["agent"]
    assert "behavior.ret_norm.high" in checkpoint["agent"]
    assert not list(tmp_path.glob("*.tmp"))  # the atomic write left no temporary file
    # --video-every 10 (the default): no video of the untrained policy at frame 0, one of the last
    # evaluation's episode, the 64×64 view drawn 4× beside the 256×256 render of the same state.
    import imageio.v2 as imageio
    (video,) = (tmp_path / "videos").glob("*.*")
    assert video.stem == "00000800"
    frames = np.stack(list(imageio.mimread(video, memtest=False)))
    assert frames.shape[1:] == (256, 256 + 4 + 256, 3) and len(frames) == 50  # 50 agent steps per episode
    assert result["eval/length"] == 50


# ------------------------------------------------------------------------------ learning
def random_policy_return(episodes=20, seed=123, task="synthetic_dot"):
    import envs
    env = envs.make_env(task, seed)
    rng = np.random.default_rng(seed)
    total = []
    for _ in range(episodes):
        obs, score = env.reset(), 0.0
        while not obs["is_last"]:
            action = (np.eye(env.action_dim)[rng.integers(env.action_dim)] if env.discrete
                      else rng.uniform(-1, 1, env.action_dim))
            obs = env.step(action)
            score += obs["reward"]
        total.append(score)
    return float(np.mean(total))


@pytest.mark.learning
def test_end_to_end_learning_beats_random_policy(tmp_path):
    """The debug agent learns to steer the dot to the centre from pixels within a few minutes.

    A random policy scores about −54 per episode; moving straight to the centre scores about
    −5. Measured with these settings (seed 0, 2-core CPU): about −12 after 6,000 frames
    (~750 updates). The assertion asks for a clear margin over the random policy.
    """
    random_return = random_policy_return()
    cfg = small_config(tmp_path, steps=7000, envs=1, batch_size=16, batch_length=16, train_ratio=64,
                       eval_every=7000, eval_episodes=10, lr=3e-4, warmup=50, image_size=32,
                       log_every=1000, replay_capacity=7000)
    result = train.main(cfg)
    print(f"random {random_return:.1f}, learned {result['eval/return']:.1f}")
    assert result["eval/return"] > random_return + 20, (random_return, result)


@pytest.mark.learning
def test_end_to_end_learning_with_discrete_actions(tmp_path):
    """The discrete-action agent (one-hot policy, 1 % unimix, straight-through samples, greedy
    argmax in evaluation) learns synthetic_dot_discrete from pixels: five moves (stay, right,
    left, up, down). The same settings as the continuous test above."""
    random_return = random_policy_return(task="synthetic_dot_discrete")
    cfg = small_config(tmp_path, task="synthetic_dot_discrete", steps=7000, envs=1, batch_size=16,
                       batch_length=16, train_ratio=64, eval_every=7000, eval_episodes=10, lr=3e-4, warmup=50,
                       image_size=32, log_every=1000, replay_capacity=7000)
    result = train.main(cfg)
    print(f"random {random_return:.1f}, learned {result['eval/return']:.1f}")
    assert result["eval/return"] > random_return + 20, (random_return, result)


def official_schedule(iterations, envs, repeat, batch_size, batch_length, train_ratio, pretrain=0):
    """Updates per loop iteration in the official trainer, written out: frames are counted
    before each env step, training starts once frames // (envs·repeat) > T + 1; that iteration
    does ``pretrain`` updates (a Once), then DreamerV3's Every(B·T·repeat/ratio) counts them."""
    every = batch_size * batch_length / train_ratio * repeat
    step, started, last, counts = 0, False, None, []
    for iteration in range(1, iterations + 1):
        if iteration > 1:
            step += envs * repeat  # no episode ends within this short run
        count = 0
        if step // (envs * repeat) > batch_length + 1:
            if not started:
                started, count = True, pretrain
            elif last is None:
                last, count = step, 1
            else:
                count = int((step - last) / every)
                last += every * count
        counts.append(count)
    return counts


def test_update_schedule_matches_the_official_trainer(tmp_path, monkeypatch):
    """The number of updates at each of the first iterations of a real run equals the official
    schedule (start after T + 1 steps' frames per env, then 0, 1, and one per 8 frames)."""
    cfg = small_config(tmp_path, steps=120, envs=2, eval_every=10_000, log_every=10_000)
    calls = []
    real = train.updates_due

    def recording(progress, *args):
        count = real(progress, *args)
        calls.append((progress.iteration, count))
        return count

    monkeypatch.setattr(train, "updates_due", recording)
    train.main(cfg)
    iterations = 120 // 4 + 1  # 4 frames an iteration after the reset iteration
    expected = official_schedule(iterations, envs=2, repeat=2, batch_size=4, batch_length=8, train_ratio=8)
    ours = [0] * iterations
    for iteration, count in calls:
        ours[iteration - 1] = count
    assert expected[:11] == [0] * 11 and expected[11] == 1 and sum(expected) > 5  # the schedule's shape
    assert ours == expected
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    assert state["agent"]["updates"] == sum(expected)


def test_a_second_trainer_on_the_same_folder_stops_with_one_line(tmp_path, capsys):
    """While one train.py holds the run folder's lock, another on the same --logdir exits with code
    2 and one error line, and the first one's files stay as they were."""
    import fcntl
    holder = open(tmp_path / ".lock", "w")
    fcntl.flock(holder, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as a running trainer holds it
    (tmp_path / "metrics.jsonl").write_text('{"step": 0}\n')
    code = train.cli(["--task", "synthetic_dot", "--size", "debug", "--envs", "1", "--steps", "100",
                      "--batch-size", "2", "--batch-length", "4", "--image-size", "16", "--replay-capacity", "400",
                      "--logdir", str(tmp_path)])
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]
    assert code == 2 and len(errors) == 1 and "another train.py is running" in errors[0]
    assert (tmp_path / "metrics.jsonl").read_text() == '{"step": 0}\n'
    holder.close()


def test_video_frames_put_the_agents_view_beside_the_render():
    """Each video frame: the view with each pixel repeated, a white bar, the render of the same step."""
    from infra.video import side_by_side
    rng = np.random.default_rng(0)
    views = rng.integers(0, 256, (3, 8, 8, 3), dtype=np.uint8)
    renders = rng.integers(0, 256, (3, 32, 32, 3), dtype=np.uint8)
    frames = side_by_side(views, renders, gap=2)
    assert frames.shape == (3, 32, 32 + 2 + 32, 3) and frames.dtype == np.uint8
    for t in range(3):
        for row in range(32):
            for col in range(32):
                assert np.array_equal(frames[t, row, col], views[t, row // 4, col // 4])
        assert (frames[t, :, 32:34] == 255).all()
        assert np.array_equal(frames[t, :, 34:], renders[t])
    assert side_by_side(None, renders) is renders  # state observations: the render alone


def test_evaluation_envs_waste_no_episode_where_a_count_allows():
    """An evaluation plays rounds of one episode per env: the count opened never takes more rounds
    than min(episodes, envs) envs would, and plays no episode only to drop it whenever a count
    between min(episodes, envs) and 2·envs divides the episodes."""
    from infra.run_envs import eval_env_count
    assert eval_env_count(10, 4) == 5 and eval_env_count(5, 4) == 5 and eval_env_count(10, 16) == 10
    assert eval_env_count(100, 4) == 4 and eval_env_count(9, 4) == 3 and eval_env_count(1, 1) == 1
    for episodes in range(1, 41):
        for envs in range(1, 17):
            n, low = eval_env_count(episodes, envs), min(episodes, envs)
            rounds = -(-episodes // n)
            assert 1 <= n <= min(episodes, 2 * envs)
            assert rounds <= -(-episodes // low)
            if any(episodes % k == 0 for k in range(low, min(episodes, 2 * envs) + 1)):
                assert n * rounds == episodes, (episodes, envs, n)


class RoundsVector:
    """Two fake envs: in round r (the r-th reset) env j's episode lasts j + 2 steps of reward
    10 r + j + 1 each, and keeps paying after its is_last (which evaluate must ignore)."""

    num_envs = 2

    def __init__(self):
        self.round, self.t = -1, 0

    def _obs(self, reward, last):
        return {"reward": np.asarray(reward, np.float32), "is_first": np.array([self.t == 0] * 2),
                "is_last": np.asarray(last), "is_terminal": np.zeros(2, bool)}

    def reset(self):
        self.round, self.t = self.round + 1, 0
        return self._obs([0, 0], [False, False])

    def step(self, action):
        self.t += 1
        return self._obs([10 * self.round + j + 1 for j in range(2)], [self.t == j + 2 for j in range(2)])


class StillAgent:
    def initial_state(self, count, device):
        return None

    def act(self, obs, state, explore):
        return torch.zeros(len(obs["reward"]), 1), state


def test_evaluate_reports_the_mean_and_std_of_the_episodes_it_keeps():
    """5 episodes on 2 envs: 3 rounds, of which the last keeps env 0's episode only; rewards after
    an episode's is_last do not count."""
    result = train.evaluate(StillAgent(), RoundsVector(), 5, torch.device("cpu"))
    kept = [(j + 2) * (10 * r + j + 1) for r in range(3) for j in range(2)][:5]  # 2, 6, 22, 36, 42
    lengths = [j + 2 for r in range(3) for j in range(2)][:5]
    assert result["eval/return"] == pytest.approx(np.mean(kept))
    assert result["eval/return_std"] == pytest.approx(np.sqrt(np.mean((np.array(kept) - np.mean(kept)) ** 2)))
    assert result["eval/length"] == pytest.approx(np.mean(lengths))


@pytest.mark.slow
@pytest.mark.parametrize("task, suite", [("atari_pong", "atari"), ("crafter_reward", "crafter"),
                                         ("memorymaze_9x9", "memory_maze")])
def test_dry_run_of_each_discrete_suite(task, suite):
    """Each optional discrete-action suite builds, renders and updates (skipped without its extra);
    its benchmark protocol is printed."""
    import importlib
    missing = importlib.import_module(f"suites.{suite}").missing_extra()
    if missing:
        pytest.skip(missing)
    result = run_cli("--task", task, "--size", "debug", "--dry-run", "--batch-size", "4", "--batch-length", "8")
    assert result.returncode == 0, result.stderr
    assert f"benchmark protocol of {task}: " in result.stderr
    assert "rendered one observation: image (64, 64, 3) uint8" in result.stderr and "update time" in result.stderr
