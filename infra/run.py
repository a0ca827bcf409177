r"""The run's lifecycle around Algorithm 1: start (or resume) it, evaluate, checkpoint, stop.

``train.train`` reads as the paper's loop; everything it needs that the paper does not describe
sits behind the ``Run`` object here, whose methods say what they do. What it runs on is passed
in, never imported: the agent's and the envs' factories (``train.build_agent``,
``train.open_envs``) and the Config fields a resume must keep:

    with Run(cfg, build_agent, open_envs, must_match) as run:  # folder locked, checkpoint read, envs
        ...                                     # started, agent and replay built (and restored)
        run.evaluation_due() / run.evaluated(result)    # at frame 0 and every eval_every; checkpoint
        run.stop_if_signalled()                         # SIGINT/SIGTERM: checkpoint, then Stopped
        run.collected(obs)                              # frames, episodes, training returns
        run.updated(result, sample)                     # skip counting, train-metric records

The run folder is locked before anything in it is read, and nothing in it is written before the
checkpoint, the envs, the model and the replay have all been checked, so bad input leaves an
earlier run's files as they were (the lock file that taking the lock created is removed again;
docs/runs.md).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import sys
from pathlib import Path

import numpy as np
import torch

from infra import checkpoint
from infra.device import replay_device as choose_replay_device, resolve_device, to_device
from infra.lock import LogdirLock
from infra.logger import Logger
from infra.memory import check_replay_memory
from infra.projection import UpdateClock, wants_projection
from infra.replay_files import PersistentReplay
from infra.run_envs import env_seed, env_setup_errors, eval_env_count, start_envs
from infra.signals import StopSignals
from infra.skips import NonFiniteUpdates, SkipGuard  # noqa: F401  (NonFiniteUpdates: part of this interface)
from infra.video import side_by_side, write_video
from replay import replay_spec


class Stopped(Exception):
    """SIGINT/SIGTERM arrived; a checkpoint was saved. ``exit_code`` is 128 + the signal number."""

    def __init__(self, signum: int, step: int, logdir: Path):
        super().__init__(f"stopped by {signal.Signals(signum).name} at frame {step}: checkpoint saved in "
                         f"{logdir}; run the same command again to resume")
        self.exit_code = 128 + signum


@dataclasses.dataclass
class Progress:
    """The loop's counters (the update count lives in the agent); saved in every checkpoint."""

    step: int = 0  # environment frames so far, action repeat included
    iteration: int = 0  # loop iterations: one agent step in every env
    episodes: int = 0  # finished training episodes
    training: bool = False  # the update schedule has started (train.updates_due)
    last_update_frame: float = -1.0  # frame the train-ratio schedule last counted from (−1: not yet)
    next_eval: int = 0  # frame of the next evaluation and checkpoint
    next_log: int = 0  # frame of the next train-metrics record
    skips_in_a_row: int = 0  # consecutive updates skipped for a non-finite loss or gradient


def report_model(cfg, agent) -> None:
    """Print the config and the parameter counts to stderr."""
    print(json.dumps(dataclasses.asdict(cfg)), file=sys.stderr)
    counts = agent.parameter_counts()
    print("parameters: " + ", ".join(f"{name} {count:,}" for name, count in counts.items()), file=sys.stderr)
    untrained = {}  # what the optimiser never sees (the slow critic, a baseline's targets), by module
    for name, param in agent.named_parameters():
        if not param.requires_grad:
            module = ".".join(name.split(".")[:2])  # behavior.slow_critic, world_model.<term's module>
            untrained[module] = untrained.get(module, 0) + param.numel()
    if untrained:
        print("not trained: " + ", ".join(f"{name} {count:,}" for name, count in untrained.items()), file=sys.stderr)


# ------------------------------------------------------------------------------- the run
class Run:
    """Everything around Algorithm 1 for one run folder; a context manager (see the module docstring).

    Args:
        cfg: the run's ``config.Config``.
        build_agent: callable(cfg, obs_space, action_dim, device, discrete) → Agent.
        open_envs: callable(cfg, seed, count, evaluation=False) → a vector env of the task
            (``train.open_envs``); ``evaluation``: the envs of ``train.evaluate``.
        must_match: Config fields a resumed run must share with its checkpoint.
        frames_per_update: frames collected per update (``train.frames_per_update_of``): a CPU
            run of the paper's recipe projects its time from it (``infra/projection.py``).
    """

    def __init__(self, cfg, build_agent, open_envs, must_match, frames_per_update: float | None = None):
        self.cfg, self.device = cfg, resolve_device(cfg.device)
        assert cfg.logdir, "train.train names the run folder (infra.cli.default_logdir)"
        self.logdir = checkpoint.check_logdir(Path(cfg.logdir))
        self.config = dataclasses.asdict(cfg)
        self.must_match, self.saved, self.complete = must_match, None, False  # read in __enter__, once locked
        self.progress = Progress()  # next_log 0: the first update writes a train record
        self.build_agent, self.open_envs = build_agent, open_envs
        self.train_envs = self.eval_envs = self.logger = self._lock = None
        self.result, self.scores, self.saved_at = {}, np.zeros(cfg.envs), None
        self.current = self.previous = None  # checkpoint.summary of checkpoint.pt, checkpoint-previous.pt
        self._evaluation_rng = None  # the generators as the current evaluation began
        self._stop = StopSignals()
        self.frames_per_update, self._clock = frames_per_update, None
        self.skips = SkipGuard(self)  # updates skipped for a NaN/Inf: counted, and too many in a row stop the run

    def _read_checkpoint(self) -> None:
        """The checkpoint to resume from (None: a fresh run), its counters and the two kept checkpoints."""
        counter_names = [item.name for item in dataclasses.fields(Progress)]
        self.saved = checkpoint.read(self.logdir, self.config, self.must_match, counter_names)  # None: fresh
        if self.saved:
            self.progress = Progress(**{name: self.saved["counters"][name] for name in counter_names})
            self.current, previous = checkpoint.summary(self.saved), self.saved.get("previous")
            path = self.logdir / checkpoint.PREVIOUS  # a second name of checkpoint.pt after a crash mid-write
            kept = path.is_file() and not os.path.samefile(path, self.logdir / "checkpoint.pt")
            self.previous = previous if previous and kept else None
        self.complete = self.progress.step >= self.cfg.steps

    def __enter__(self):
        self._lock = LogdirLock(self.logdir)  # one trainer per run folder, before anything in it is read
        try:
            self._read_checkpoint()
            if self.complete:
                return self
            self._start()
        except BaseException:
            self._close_envs()
            self._lock.release()  # takes back what the lock created, unless the run wrote there
            self._lock = None
            raise
        return self

    def _start(self) -> None:
        """Envs, agent and replay (restored from the checkpoint), then the run folder's first write."""
        cfg, p = self.cfg, self.progress
        self.train_envs = start_envs(self.open_envs, cfg, env_seed(cfg, p.step), cfg.envs)
        self.eval_envs = start_envs(self.open_envs, cfg, env_seed(cfg, p.step),
                                    eval_env_count(cfg.eval_episodes, cfg.envs), evaluation=True)
        with env_setup_errors():
            self.obs = self.train_envs.reset()  # new episodes, after a resume too (env state is not saved)
        envs_ = self.train_envs
        self.agent = self.build_agent(cfg, envs_.obs_space, envs_.action_dim, self.device, envs_.discrete)
        report_model(cfg, self.agent)
        spec = replay_spec(envs_.obs_space, envs_.action_dim, cfg.stoch, cfg.classes, cfg.deter)
        replay_device = choose_replay_device(self.device, cfg.replay_on_device)
        check_replay_memory(cfg, spec, replay_device)
        self.replay = PersistentReplay(cfg.replay_capacity, cfg.envs, spec, device=replay_device,
                                       seed=cfg.seed, directory=self.logdir / "replay")
        if self.saved:
            for warning in checkpoint.restore(self.saved, self.agent, self.replay, self.logdir / "checkpoint.pt"):
                print(f"warning: {warning}", file=sys.stderr)
            print(f"resuming at frame {p.step} ({int(self.agent.updates)} updates, {len(self.replay)} replay "
                  "steps); the envs start new episodes", file=sys.stderr)
        self._lock.keep()  # the folder is now the run's, whatever happens next
        checkpoint.prepare(self.logdir, self.config, self.saved, self.replay, self.previous)  # the first write
        self.logger = Logger(self.logdir, cfg.steps, start=p.step, wandb_project=getattr(cfg, "wandb", ""),
                             config=self.config)
        if self.frames_per_update and wants_projection(cfg, self.device):
            self._clock = UpdateClock(math.ceil((cfg.steps - p.step) / self.frames_per_update), cfg.size)
        if self.saved:
            checkpoint.set_rng_state(self.saved["rng"])  # last: nothing since the checkpoint has drawn
            self.saved = None  # the weights are in the agent now; the counters and summaries stay
        self._stop.__enter__()

    def __exit__(self, *exc):
        if self.logger is not None:
            self.logger.close()
        self._close_envs()
        if self._lock is not None:
            self._lock.release()
        self._stop.__exit__(*exc)  # last: a SIGTERM while the envs close changes nothing
        return False

    def _close_envs(self):
        for env in (self.train_envs, self.eval_envs):
            if env is not None:
                env.close()

    @property
    def stop(self) -> StopSignals:
        """The signal flag; ``stop.signal`` is set once SIGINT/SIGTERM arrived."""
        return self._stop

    def to_device(self, data: dict) -> dict:
        return to_device(data, self.device)

    # --------------------------------------------------------------------------- evaluation
    def evaluation_due(self) -> bool:
        """At frame 0, every ``eval_every`` frames and at the end. When due, the generators' states
        are noted: a stop inside the evaluation checkpoints them (``evaluated``)."""
        due = self.progress.step >= self.progress.next_eval or self.progress.step >= self.cfg.steps
        if due:
            self._evaluation_rng = checkpoint.rng_state()
        return due

    def video_due(self) -> bool:
        """Every ``video_every``-th evaluation and the last one record a video; the frame-0
        evaluation (an untrained policy, minutes of software rendering on a CPU) does not."""
        p, cfg = self.progress, self.cfg
        if cfg.video_every <= 0 or p.step == 0:
            return False
        return (p.next_eval // cfg.eval_every) % cfg.video_every == 0 or p.step >= cfg.steps

    def evaluated(self, result: dict | None) -> None:
        """Record an evaluation, its video if any, and checkpoint. None: a signal cut it short;
        then checkpoint the run as it was when the evaluation began (the evaluation only drew from
        the generators), so that the resumed run redoes it exactly, and raise ``Stopped``."""
        if result is None:
            if self.saved_at != self.progress.step:
                self.save_checkpoint(rng=self._evaluation_rng)
            raise Stopped(self._stop.signal, self.progress.step, self.logdir)
        p = self.progress
        frames, renders = result.pop("frames", None), result.pop("renders", None)
        if renders is not None:
            frames = side_by_side(frames, renders)
            path = write_video(self.logdir / "videos" / f"{p.step:08d}", frames)
            self.logger.video("eval/video", frames, p.step)
            print(f"\nwrote {path}", file=sys.stderr)
        self.result = result
        self.logger.write(p.step, result)
        while p.next_eval <= p.step:
            p.next_eval += self.cfg.eval_every
        self.save_checkpoint()

    def save_checkpoint(self, rng: dict | None = None) -> None:
        """Checkpoint the agent, the replay, the counters and the random generators (``rng``, or
        as they are now); the checkpoint before it is kept as checkpoint-previous.pt if a finite
        update came after it (``checkpoint.write``)."""
        updates = int(self.agent.updates)
        counters = {**dataclasses.asdict(self.progress), "updates": updates}
        confirmed = self.current is not None and updates > self.current["updates"]
        self.current, self.previous = checkpoint.write(
            self.logdir, self.agent, self.replay, counters, self.config, self.logdir / "metrics.jsonl", rng=rng,
            current=self.current, previous=self.previous, confirmed=confirmed)
        self.saved_at = self.progress.step

    def stop_if_signalled(self) -> None:
        """At a safe point (counters, replay and agent agree): checkpoint and raise ``Stopped``."""
        if self._stop.signal is not None:
            if self.saved_at != self.progress.step:
                self.save_checkpoint()
            raise Stopped(self._stop.signal, self.progress.step, self.logdir)

    # --------------------------------------------------------------------------- collection
    def collected(self, obs: dict) -> None:
        """Count the frames of this iteration (an env that returned its reset observation added
        none) and log the training episodes that ended."""
        p = self.progress
        p.step += self.cfg.action_repeat * int((~obs["is_first"]).sum())
        p.iteration += 1
        self.scores += obs["reward"]
        for index in np.flatnonzero(obs["is_last"]):
            p.episodes += 1
            stats = {f"episode/{key}": float(obs[key][index]) for key in self.train_envs.log_keys}
            self.logger.write(p.step, {"episode/return": float(self.scores[index]), **stats})
            self.scores[index] = 0.0
        self.logger.progress(p.step, int(self.agent.updates))

    # --------------------------------------------------------------------------- updates
    def updated(self, result, sample: dict) -> None:
        """Book an update (``agent.UpdateResult``): skip counting and the train metrics.

        With the replay in host memory the skip flag is read at every update (the write-back
        copies the latents there anyway): a skipped update (non-finite loss or gradient) writes
        its ``opt/skipped`` record, and ``max_skips`` in a row stop the run there. With the replay
        on the GPU nothing is read: the consecutive skips are counted on the device and read with
        the train metrics, which a run of ``max_skips`` (or more) since the last read stops. Writes
        the train metrics every ``log_every`` frames (the only updates whose metrics are copied to
        the host), with the collapse monitor. The result's latents are the replay's to write back
        either way (a skipped update's are the stored ones).
        """
        p, agent = self.progress, self.agent
        if self._clock is not None:
            self._clock.tick()  # a CPU run of the paper's recipe says once how long it will take
        logged, skips = p.step >= p.next_log, {}
        if self.replay.device.type == "cpu":
            if not self.skips.on_host(bool(result.finite), sample):
                return
        else:
            in_a_row = self.skips.on_device(result.finite, sample, read=logged)
            if logged:
                p.skips_in_a_row = in_a_row
                skips = {"opt/skips_in_a_row": in_a_row} if in_a_row else {}
        if logged:
            metrics = result.floats()  # one copy from the device for all of them
            ranks = agent.latent_ranks(self.to_device(sample))  # the collapse monitor, on this batch
            metrics["wm/feature_rank"] = ranks["feature"]
            if "projection" in ranks:
                metrics[f"wm/{self.cfg.rep_loss}/effective_rank"] = ranks["projection"]
            updates, skipped = (int(count) for count in torch.stack([agent.updates, agent.skipped]).tolist())
            self.logger.write(p.step, {f"train/{k}": v for k, v in metrics.items()}
                              | {"opt/updates": updates, "opt/skipped": skipped} | skips)
            while p.next_log <= p.step:
                p.next_log += self.cfg.log_every
            self.logger.progress(p.step, updates)  # the bar's update count
