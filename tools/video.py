r"""What a trained agent does: one greedy episode of a run's checkpoint as a video.

    python tools/video.py RUN_DIR --out episode.mp4 [--seed 0] [--size 256] [--stills strip.png]

From the run's checkpoint (``tools/_run.load_run``) the greedy policy (the mode of π on the
filtering posterior, as in the evaluations of paper §4; ``train.evaluate``) plays one episode of
the run's task in an env seeded ``--seed``. Each frame shows what the agent saw, its 64×64 view
with each pixel drawn as a block, beside a ``--size`` × ``--size`` render of the same state
from the same camera; a state-observation run gets the render alone. The same frames as the
videos ``train.py --video-every`` writes during training, for any checkpoint, at any time.

``--out`` ends in .mp4 (imageio's ffmpeg; a .gif is written instead where no ffmpeg can be
found) or .gif. ``--stills`` also writes ``--count`` evenly spaced frames as one picture, for
documents. The tool only reads the run folder.
"""

from __future__ import annotations

import os
import sys

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if REPO_ROOT not in sys.path:
    sys.path.insert(0, REPO_ROOT)

import numpy as np  # noqa: E402
import torch  # noqa: E402

from tools import _common  # noqa: E402
from tools import _run  # noqa: E402
from tools._common import ToolError  # noqa: E402

VIDEOS = (".mp4", ".gif")


def greedy_episode(run, seed: int, size: int) -> tuple[np.ndarray, dict]:
    r"""One greedy episode of ``run``'s agent: the video frames (T, H, W', 3) uint8 and the result
    of ``train.evaluate`` (``eval/return``, ``eval/length``, ``eval/success`` on Meta-World)."""
    import train
    from infra.video import side_by_side

    cfg = run.cfg
    try:
        env = train.open_envs(cfg, seed, 1)  # the run's env settings (envs.env_kwargs), distraction included
    except (ValueError, RuntimeError, ImportError, OSError) as exc:
        raise ToolError(f"cannot make the run's env {cfg.task!r}: "
                        f"{(str(exc).strip().splitlines() or [type(exc).__name__])[0]}") from None
    try:
        with torch.no_grad():
            result = train.evaluate(run.agent, env, 1, run.device, video=size)
    finally:
        env.close()
    frames = side_by_side(result.pop("frames"), result.pop("renders"))
    return frames, result


def write_stills(frames: np.ndarray, out, count: int, title: str, dpi: int) -> None:
    """``count`` evenly spaced frames side by side in one picture, each titled with its step."""
    plt = _run.pyplot()
    steps = np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(int)
    height, width = frames.shape[1:3]
    fig, axes = plt.subplots(len(steps), 1, figsize=(width / 100 * 1.1, len(steps) * height / 100 * 1.15),
                             squeeze=False)
    for ax, step in zip(axes[:, 0], steps):
        ax.imshow(frames[step])
        ax.set_title(f"step {step}", fontsize=8)
        ax.axis("off")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    _run.save_figure(fig, out, dpi)


def build_parser():
    parser = _common.ArgumentParser(
        prog="python tools/video.py",
        description="One greedy episode of a run's checkpoint as a video: the agent's view beside a larger render "
                    "of the same state.")
    parser.add_argument("run", metavar="RUN_DIR", help="a train.py run folder (config.json, checkpoint.pt)")
    parser.add_argument("--out", default="episode.mp4", help="the video (.mp4 or .gif; default episode.mp4)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the env the episode is played in (default 0)")
    parser.add_argument("--size", type=int, default=256, help="pixels of the render beside the view (default 256)")
    parser.add_argument("--fps", type=int, default=25, help="frames per second of the video (default 25)")
    parser.add_argument("--stills", default=None, help="also write evenly spaced frames as one picture (.png, ...)")
    parser.add_argument("--count", type=int, default=4, help="frames in --stills (default 4)")
    parser.add_argument("--device", default="cpu", help="cpu (default), cuda, cuda:N or auto")
    parser.add_argument("--dpi", type=int, default=100, help="resolution of --stills (default 100)")
    return parser


def main(argv=None) -> int:
    from infra.video import write_video

    args = build_parser().parse_args(argv)
    for name in ("fps", "count", "dpi"):
        if getattr(args, name) < 1:
            raise ToolError(f"--{name} must be a positive integer, got {getattr(args, name)}")
    if args.size < 16:
        raise ToolError(f"--size must be 16 or more, got {args.size}")
    path = _run.check_run_folder(args.run)
    out = _run.check_out(args.out, path, VIDEOS)
    stills = _run.check_out(args.stills, path, option="--stills") if args.stills else None
    run = _run.load_run(path, args.device)
    frames, result = greedy_episode(run, args.seed, args.size)
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix.lower() == ".gif":
        import imageio.v2 as imageio
        imageio.mimwrite(out, list(frames), duration=1 / args.fps, loop=0)
        written = out
    else:
        written = write_video(out.with_suffix(""), frames, fps=args.fps)
    score = ", ".join(f"{key.split('/')[1]} {value:.1f}" for key, value in result.items())
    print(f"{path}: {run.cfg.task}, {int(run.agent.updates)} updates; greedy episode (env seed {args.seed}): {score}")
    print(f"wrote {written} ({len(frames)} frames of {frames.shape[1]}×{frames.shape[2]})")
    if stills is not None:
        title = f"{run.cfg.task} ({run.cfg.rep_loss}, {int(run.agent.updates)} updates): {score}"
        write_stills(frames, stills, args.count, title, args.dpi)
        print(f"wrote {stills}")
    return 0


if __name__ == "__main__":
    sys.exit(_common.run_tool(main))
