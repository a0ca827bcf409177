r"""Perturbation saliency of a trained agent's actor and critic (paper §5, the saliency figure).

    python tools/saliency.py RUN_DIR --out saliency.png [--frames 4] [--patch 5] [--sigma 3] [--stride 2]

The paper compares where R2-Dreamer and the decoder baseline look on DMC-Subtle (§5): R2-Dreamer's
actor and critic react to the small task-critical object (reacher's target), the decoder's much
less. This tool makes that picture for any pixel run (every ``rep_loss``: r2, dreamer, infonce,
dreamerpro), so the comparison is one command per run. From the run's checkpoint it plays one
greedy episode (seeded), keeps ``--frames`` evenly spaced frames with the RSSM state before each,
and at each frame blurs the image locally, one Gaussian patch at a time (Greydanus et al. 2018,
"Visualizing and Understanding Atari Agents"):

    Φ(o, i, j) = o ⊙ (1 − M_ij) + blur_σ(o) ⊙ M_ij,    M_ij(x, y) = exp(−((y − i)² + (x − j)²) / (2 r²))

with r = ``--patch`` and σ = ``--sigma`` (Greydanus et al.'s r = 5, σ = 3), the centres (i, j) on
a grid of ``--stride`` pixels. Every perturbed image goes through the posterior step from the same
previous state (z_{t−1}, h_{t−1}, a_{t−1}) — batched — and is scored on the actor's mean action
and the critic's value:

    f = [z_t, h_t],   h_t = f_θ(h_{t−1}, z_{t−1}, a_{t−1}),   z_t ~ q(z_t | h_t, e_t = f_o(o))
    S_π(i, j) = ½ ‖μ_π(f(o)) − μ_π(f(Φ(o, i, j)))‖²
    S_V(i, j) = ½ (V(f(o)) − V(f(Φ(o, i, j))))²

The posterior sample uses the same noise for the clean and the perturbed images. h_t does not
see o_t, so the image reaches π and V only through the one-hot sample z_t: with fresh noise for
each image, z_t would differ between two copies of the *same* image and the score would measure
the sampling noise (S > 0 everywhere). With shared Gumbel noise g (z = onehot(argmax(log p + g)),
exactly how ``OneHotCategorical.sample`` draws) an unchanged image scores exactly 0 and only the
image's effect on the posterior counts. The scores are averaged over ``--samples`` draws of g
(the expected change of the agent's own sampled feature, smoother than one all-or-nothing draw);
``--samples 0`` uses the posterior's mode instead (z = onehot(argmax p), deterministic).

The figure: one row per kept frame, columns observation / actor saliency / critic saliency, each
map normalised by its own maximum (printed) and laid over the frame, upsampled ``--zoom`` times.
"""

from __future__ import annotations

import math
import os
import sys

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if REPO_ROOT not in sys.path:
    sys.path.insert(0, REPO_ROOT)

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from tools import _common  # noqa: E402
from tools import _run  # noqa: E402
from tools._common import ToolError  # noqa: E402

ACTOR_COLOUR, CRITIC_COLOUR = (0.0, 0.45, 1.0), (1.0, 0.15, 0.0)  # Greydanus et al.: blue actor, red critic


# ------------------------------------------------------------------------------ perturbation
def gaussian_kernel(sigma: float) -> torch.Tensor:
    r"""The 1-D Gaussian w_k ∝ exp(−k² / (2σ²)), k = −R … R with R = ⌊4σ + ½⌋, Σ w = 1."""
    radius = int(4.0 * sigma + 0.5)
    offsets = torch.arange(-radius, radius + 1, dtype=torch.float64)
    weights = torch.exp(-offsets.square() / (2.0 * sigma * sigma))
    return weights / weights.sum()


def _reflect(index: torch.Tensor, size: int) -> torch.Tensor:
    """Indices outside 0 … size − 1 mirrored at the edges, edge pixel repeated (… b a | a b … y z | z y …)."""
    period = index.remainder(2 * size)
    return torch.where(period < size, period, 2 * size - 1 - period)


def gaussian_blur(image: torch.Tensor, sigma: float) -> torch.Tensor:
    r"""blur_σ(o): a separable Gaussian filter over height and width, each channel on its own.

        blur(o)[y, x] = Σ_{k,l} w_k w_l o[y + k, x + l],   w = ``gaussian_kernel(σ)``

    outside the image the pixels are mirrored with the edge repeated (scipy.ndimage's "reflect").

    Args:
        image: (..., H, W, C) float.
        sigma: σ in pixels (0: no blur).
    Returns:
        (..., H, W, C) float64.
    """
    image = image.double()
    if sigma <= 0:
        return image
    weights = gaussian_kernel(sigma).to(image.device)  # (2R + 1,)
    radius = (weights.shape[0] - 1) // 2
    for dim in (-3, -2):  # height, then width
        size = image.shape[dim]
        index = _reflect(torch.arange(-radius, size + radius, device=image.device), size)
        padded = image.index_select(dim, index)  # (..., H + 2R, W, C) or (..., H, W + 2R, C)
        image = sum(weights[k] * padded.narrow(dim, k, size) for k in range(2 * radius + 1))
    return image


def grid_centres(size: int, stride: int) -> torch.Tensor:
    r"""Mask centres along one side: c_k = k·stride + (stride − 1)/2, k = 0 … ⌈size/stride⌉ − 1.

    Cell k of the score map then covers pixels k·stride … k·stride + stride − 1, and bilinear
    upsampling by ``stride`` (half-pixel centres) puts every score back on its centre.
    """
    return torch.arange(math.ceil(size / stride), dtype=torch.float64) * stride + (stride - 1) / 2


def gaussian_masks(height: int, width: int, stride: int, patch: float) -> torch.Tensor:
    r"""M_ij(y, x) = exp(−((y − c_i)² + (x − c_j)²) / (2 r²)) for every grid centre (c_i, c_j).

    Returns:
        (P, H, W) float64 with P = rows · cols, row-major over the centres (``grid_centres``).
    """
    rows, cols = grid_centres(height, stride), grid_centres(width, stride)
    y = torch.arange(height, dtype=torch.float64)
    x = torch.arange(width, dtype=torch.float64)
    dy = (y[None, :] - rows[:, None]).square()  # (rows, H)
    dx = (x[None, :] - cols[:, None]).square()  # (cols, W)
    masks = torch.exp(-(dy[:, None, :, None] + dx[None, :, None, :]) / (2.0 * patch * patch))  # (rows, cols, H, W)
    return masks.reshape(-1, height, width)


def perturb(image: torch.Tensor, blurred: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
    r"""Φ(o, i, j) = o ⊙ (1 − M_ij) + blur(o) ⊙ M_ij for a stack of masks.

    Args:
        image, blurred: (H, W, C) the observation o and blur_σ(o).
        masks: (P, H, W).
    Returns:
        (P, H, W, C) float32 images on the 0 … 255 scale (not rounded: the encoder takes floats).
    """
    assert image.shape == blurred.shape and masks.shape[1:] == image.shape[:2], \
        f"image {tuple(image.shape)}, blurred {tuple(blurred.shape)}, masks {tuple(masks.shape)}"
    masks = masks.unsqueeze(-1).to(blurred.dtype)  # (P, H, W, 1)
    return (image.to(blurred.dtype) * (1.0 - masks) + blurred * masks).float()


# ------------------------------------------------------------------------------ scores
def gumbel_uniforms(samples: int, stoch: int, classes: int, generator: torch.Generator | None = None):
    """(samples, S, K) uniforms u for the shared Gumbel noise g = −log(−log u); None for 0 samples (the mode)."""
    if samples <= 0:
        return None
    return torch.rand(samples, stoch, classes, generator=generator)


def posterior_features(agent, images: torch.Tensor, state, is_first: torch.Tensor, uniforms=None) -> torch.Tensor:
    r"""f_t = [z_t, h_t] of each image, every one from the same previous state (paper §2).

        h_t = f_θ(h_{t−1}, z_{t−1}, a_{t−1}),  log p = log q(· | h_t, e_t),  e_t = f_o(image)
        z_t = onehot(argmax(log p + g_k)),  g_k = −log(−log u_k)   (the same u_k for every image)
        z_t = onehot(argmax(log p))                               (uniforms None: the mode)

    The step is ``rssm.obs_step`` (batched over the images, the state repeated); only its sample
    is drawn again here, with the given noise, as ``OneHotCategorical.sample`` draws it.

    Args:
        agent: the ``agent.Agent``.
        images: (P, H, W, 3) float or uint8.
        state: (stoch (1, S, K), deter (1, D), prev_action (1, A)) before this observation.
        is_first: (1,) bool, the observation starts an episode.
        uniforms: (G, S, K) uniforms in (0, 1), or None.
    Returns:
        (G, P, F) features (G = 1 for the mode).
    """
    world_model = agent.world_model
    rssm = world_model.rssm
    assert images.ndim == 4 and images.shape[-1] == 3, f"expected (P, H, W, 3) images, got {tuple(images.shape)}"
    count = images.shape[0]
    stoch, deter, prev_action = state
    embed = world_model.encoder({"image": images})  # (P, E)
    _, deter, logits = rssm.obs_step(stoch.expand(count, -1, -1), deter.expand(count, -1),
                                     prev_action.expand(count, -1), embed, is_first.expand(count))
    log_probs = rssm.dist(logits).logits  # (P, S, K) log of the unimix probabilities
    if uniforms is None:
        noisy = log_probs.unsqueeze(0)  # (1, P, S, K)
    else:
        gumbel = -torch.log(-torch.log(uniforms.to(log_probs.device).clamp(1e-20, 1.0)))  # (G, S, K)
        noisy = log_probs.unsqueeze(0) + gumbel.unsqueeze(1)  # (G, P, S, K)
    stoch = F.one_hot(noisy.argmax(-1), log_probs.shape[-1]).to(deter.dtype)  # (G, P, S, K)
    return rssm.feature(stoch, deter.unsqueeze(0).expand(stoch.shape[0], -1, -1))  # (G, P, F)


def actor_critic_outputs(agent, feat: torch.Tensor):
    """The actor's mean action μ_π(f) (G, P, A) (the class probabilities for discrete actions) and the
    critic's value V(f) (G, P)."""
    behavior = agent.behavior
    policy = behavior.policy(feat)
    action = policy.probs if behavior.discrete else policy.mean
    return action, behavior.value(feat).mean()


@torch.no_grad()
def saliency_scores(agent, image: torch.Tensor, state, is_first: torch.Tensor, masks: torch.Tensor,
                    sigma: float, uniforms=None, chunk: int = 256):
    r"""S_π and S_V of one observation for every mask (paper §5; Greydanus et al. 2018).

        S_π(i, j) = mean_k ½ ‖μ_π(f(o, g_k)) − μ_π(f(Φ(o, i, j), g_k))‖²
        S_V(i, j) = mean_k ½ (V(f(o, g_k)) − V(f(Φ(o, i, j), g_k)))²

    Args:
        agent: the ``agent.Agent``.
        image: (H, W, 3) uint8 observation o.
        state, is_first: the RSSM state before o and whether o starts an episode
            (``posterior_features``).
        masks: (P, H, W) from ``gaussian_masks``.
        sigma: σ of the blur.
        uniforms: (G, S, K) shared noise, or None for the posterior's mode.
        chunk: perturbed images per batch.
    Returns:
        actor (P,), critic (P,) float64 scores, on the CPU.
    """
    assert image.ndim == 3 and masks.shape[1:] == image.shape[:2], \
        f"image {tuple(image.shape)} and masks {tuple(masks.shape)} do not fit"
    device = next(agent.parameters()).device
    image = image.to(device)
    blurred = gaussian_blur(image, sigma)  # (H, W, 3)
    clean_action, clean_value = actor_critic_outputs(
        agent, posterior_features(agent, image[None], state, is_first, uniforms))  # (G, 1, A), (G, 1)
    actor, critic = [], []
    for start in range(0, masks.shape[0], chunk):
        images = perturb(image, blurred, masks[start:start + chunk].to(device))  # (P', H, W, 3)
        action, value = actor_critic_outputs(agent, posterior_features(agent, images, state, is_first, uniforms))
        actor.append((0.5 * (clean_action - action).double().square().sum(-1)).mean(0))  # (P',)
        critic.append((0.5 * (clean_value - value).double().square()).mean(0))  # (P',)
    return torch.cat(actor).cpu(), torch.cat(critic).cpu()


# ------------------------------------------------------------------------------ the episode
@torch.no_grad()
def greedy_episode(agent, env, device: torch.device):
    r"""Play one episode with the greedy policy (``agent.act(..., explore=False)``: the filtered
    posterior, then the actor's mode), keeping each observation with the state before it.

    Returns:
        steps: list of dicts image (H, W, 3) uint8 tensor, state (stoch (1, S, K), deter (1, D),
            prev_action (1, A)) before the observation, is_first (1,) bool;
        the episode's return.
    """
    try:
        obs = env.reset()  # the first render: a missing OpenGL backend fails here, in one line
    except (RuntimeError, OSError, ImportError) as exc:
        raise ToolError(f"the env does not render: {(str(exc).strip().splitlines() or [type(exc).__name__])[0]}") from None
    state = agent.initial_state(1, device)
    steps, total = [], 0.0
    while True:
        image = torch.as_tensor(np.ascontiguousarray(obs["image"])).to(device)  # MuJoCo's rows come flipped
        is_first = torch.as_tensor([bool(obs["is_first"])], device=device)
        steps.append({"image": image, "state": state, "is_first": is_first})
        action, state = agent.act({"image": image[None], "is_first": is_first}, state, explore=False)
        if obs["is_last"]:
            break
        obs = env.step(action[0].cpu().numpy())
        total += float(obs["reward"])
    return steps, total


def kept_frames(length: int, frames: int) -> list[int]:
    """``frames`` evenly spaced steps of an episode of ``length``: the centres of equal parts."""
    frames = min(frames, length)
    return sorted({int((k + 0.5) * length / frames) for k in range(frames)})


# ------------------------------------------------------------------------------ the picture
def upsample_scores(scores: torch.Tensor, shape: tuple, stride: int, zoom: int) -> np.ndarray:
    """(rows·cols,) scores → (H·zoom, W·zoom) map, bilinear, each grid score on its mask's centre."""
    height, width = shape
    rows, cols = math.ceil(height / stride), math.ceil(width / stride)
    grid = scores.reshape(1, 1, rows, cols).float()
    big = F.interpolate(grid, scale_factor=stride * zoom, mode="bilinear", align_corners=False)
    return big[0, 0, :height * zoom, :width * zoom].numpy()


def overlay(frame: np.ndarray, score_map: np.ndarray | None, colour, zoom: int, strength: float = 0.85) -> np.ndarray:
    r"""The frame upsampled ``zoom`` times with out = (1 − a m) o + a m c, m = S / max S ∈ [0, 1]."""
    big = np.repeat(np.repeat(frame.astype(np.float64) / 255.0, zoom, 0), zoom, 1)  # (H·zoom, W·zoom, 3)
    if score_map is None:
        return big
    peak = float(score_map.max())
    weight = (np.clip(score_map, 0, None) / peak if peak > 0 else np.zeros_like(score_map))[..., None] * strength
    return (1.0 - weight) * big + weight * np.asarray(colour)


def draw(rows: list[dict], title: str, stride: int, zoom: int):
    """rows: dicts step, image (H, W, 3) uint8, actor (P,), critic (P,) → the matplotlib figure."""
    plt = _run.pyplot()
    fig, axes = plt.subplots(len(rows), 3, figsize=(7.2, 2.45 * len(rows) + 0.5), squeeze=False)
    for axis_row, row in zip(axes, rows):
        frame = row["image"]
        shape = frame.shape[:2]
        panels = [(overlay(frame, None, None, zoom), f"observation, step {row['step']}")]
        for name, colour, symbol in (("actor", ACTOR_COLOUR, "π"), ("critic", CRITIC_COLOUR, "V")):
            scores = row[name]
            panels.append((overlay(frame, upsample_scores(scores, shape, stride, zoom), colour, zoom),
                           f"{name} $S_{symbol}$, max {float(scores.max()):.2g}"))
        for axis, (picture, label) in zip(axis_row, panels):
            axis.imshow(np.clip(picture, 0, 1), interpolation="nearest")
            axis.set_title(label, fontsize=8)
            axis.set_xticks([])
            axis.set_yticks([])
    fig.suptitle(title, fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    return fig


# ------------------------------------------------------------------------------ command line
def build_parser():
    parser = _common.ArgumentParser(
        prog="python tools/saliency.py",
        description="Perturbation saliency (Greydanus et al. 2018) of a run's actor and critic on one greedy "
                    "episode: where in the image the agent looks (paper §5). Works for every --rep-loss.")
    parser.add_argument("run", metavar="RUN_DIR", help="a train.py run folder (config.json, checkpoint.pt)")
    parser.add_argument("--out", default="saliency.png", help="the picture (.png, .pdf, .svg, .jpg; default saliency.png)")
    parser.add_argument("--frames", type=int, default=4, help="evenly spaced frames of the episode, one row each (default 4)")
    parser.add_argument("--patch", type=float, default=5.0, help="r: std of the Gaussian mask M_ij, in pixels (default 5)")
    parser.add_argument("--sigma", type=float, default=3.0, help="σ: std of the blur, in pixels (default 3)")
    parser.add_argument("--stride", type=int, default=2, help="pixels between mask centres (default 2)")
    parser.add_argument("--samples", type=int, default=8,
                        help="shared Gumbel-noise draws of the posterior sample averaged over; 0: the posterior's "
                             "mode (default 8)")
    parser.add_argument("--seed", type=int, default=None, help="episode and noise seed (default: the run's seed)")
    parser.add_argument("--zoom", type=int, default=4, help="upsampling of the frames in the picture (default 4)")
    parser.add_argument("--chunk", type=int, default=256, help="perturbed images per batch (default 256)")
    parser.add_argument("--device", default="cpu", help="cpu (default), cuda, cuda:N or auto")
    parser.add_argument("--dpi", type=int, default=100, help="resolution of the picture (default 100)")
    return parser


def check_args(args) -> None:
    for name in ("frames", "stride", "zoom", "chunk", "dpi"):
        if getattr(args, name) < 1:
            raise ToolError(f"--{name} must be a positive integer, got {getattr(args, name)}")
    if not args.patch > 0:
        raise ToolError(f"--patch must be positive, got {args.patch}")
    if not args.sigma >= 0:
        raise ToolError(f"--sigma must be 0 or more, got {args.sigma}")
    if args.samples < 0:
        raise ToolError(f"--samples must be 0 (the mode) or more, got {args.samples}")


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    check_args(args)
    path = _run.check_run_folder(args.run)
    out = _run.check_out(args.out, path)
    cfg = _run.read_config(path)
    if cfg.obs != "pixels":
        raise ToolError(f"{path}: an --obs {cfg.obs} run; saliency perturbs images: give a pixel run (--obs pixels)")
    run = _run.load_run(path, args.device, cfg)
    agent, device = run.agent, run.device
    seed = cfg.seed if args.seed is None else args.seed
    torch.manual_seed(seed)  # the posterior samples of the episode

    env = _run.make_env(cfg, seed)
    try:
        steps, episode_return = greedy_episode(agent, env, device)
    finally:
        env.close()
    print(f"{path}: {cfg.task}, rep_loss {cfg.rep_loss}, {int(agent.updates)} updates; greedy episode "
          f"(seed {seed}): {len(steps)} observations, return {episode_return:.1f}")

    height, width = cfg.image_size, cfg.image_size
    masks = gaussian_masks(height, width, args.stride, args.patch)  # (P, H, W)
    generator = torch.Generator().manual_seed(seed)
    rssm = agent.world_model.rssm
    uniforms = gumbel_uniforms(args.samples, rssm.stoch, rssm.classes, generator)
    cols = math.ceil(width / args.stride)
    rows = []
    for index in kept_frames(len(steps), args.frames):
        step = steps[index]
        actor, critic = saliency_scores(agent, step["image"], step["state"], step["is_first"], masks,
                                        args.sigma, uniforms, args.chunk)
        rows.append({"step": index, "image": step["image"].cpu().numpy(), "actor": actor, "critic": critic})
        peaks = [divmod(int(scores.argmax()), cols) for scores in (actor, critic)]
        where = [f"(y {grid_centres(height, args.stride)[r]:.1f}, x {grid_centres(width, args.stride)[c]:.1f})"
                 for r, c in peaks]
        print(f"step {index:4d}: actor S_π max {float(actor.max()):.3g} at {where[0]}, "
              f"critic S_V max {float(critic.max()):.3g} at {where[1]}")
    noise = f"{args.samples} shared noise draws" if args.samples else "posterior mode"
    title = (f"{cfg.task}, rep_loss {cfg.rep_loss}, {int(agent.updates):,} updates — saliency, "
             f"patch {args.patch:g}, blur {args.sigma:g}, stride {args.stride}, {noise}")
    _run.save_figure(draw(rows, title, args.stride, args.zoom), out, args.dpi)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(_common.run_tool(main))
