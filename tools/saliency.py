r"""Perturbation saliency of a trained agent's actor and critic (paper §5, the saliency figure).

    python tools/saliency.py RUN_DIR --out saliency.png [--frames 4] [--patch 5] [--sigma 3] [--stride 2]
                             [--json saliency.json] [--seg-supersample 4]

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

Where the mass of a map lies, measured (DeepMind Control tasks): during the episode every
observation's MuJoCo state is also rendered as a segmentation (same camera, the observation's size)
and its pixels grouped into regions — on reacher (reacher_easy, reacher_hard, reacher_subtle)
target / arm / background, on the other domains bodies / background (``geom_regions``). With S the
score map at the observation's resolution (``upsample_scores``, zoom 1) and c_r(y, x) ∈ [0, 1] the
share of pixel (y, x) in region r (0 or 1; fractional with ``--seg-supersample K`` > 1, the
segmentation rendered K times larger and averaged over each K × K block):

    mass_r = Σ S c_r / Σ S,   area_r = Σ c_r / (H W),   ratio_r = mass_r / area_r

per kept frame and map (actor, critic), and over the kept frames (``mean_shares``). ratio_r > 1: the
map concentrates on r. The table is printed; ``--json`` writes it with the per-frame numbers. Other
tasks (not DeepMind Control: no dm_control physics to segment) get no table and a note.
"""

from __future__ import annotations

import json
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

DEFAULT_SUPERSAMPLE = 4  # segmentation renders per observation side (fractional region coverage)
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
def greedy_episode(agent, env, device: torch.device, segment=None):
    r"""Play one episode with the greedy policy (``agent.act(..., explore=False)``: the filtered
    posterior, then the actor's mode), keeping each observation with the state before it.

    Args:
        segment: None, or a callable env → array called at each observation's own state: right
            after the reset or step that returned it, before the next action (``Segmenter``).
    Returns:
        steps: list of dicts image (H, W, 3) uint8 tensor, state (stoch (1, S, K), deter (1, D),
            prev_action (1, A)) before the observation, is_first (1,) bool, and with ``segment``
            regions (its result);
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
        if segment is not None:
            steps[-1]["regions"] = segment(env)  # the physics is still at this observation's state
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


# ------------------------------------------------------------------------------ regions (DeepMind Control)
GEOM = 5  # mujoco.mjtObj.mjOBJ_GEOM: the object type of a segmentation pixel that a geom covers
REACHER_ARM = ("arm", "hand", "finger")  # the bodies of the arm in dm_control's reacher.xml
# cartpole.xml: the pole (the body DMC-Subtle thins, radius 0.045 -> 0.00225) and the cart it stands on
CARTPOLE_BODIES = (("pole", "pole_1"), ("cart", "cart"))
BACKGROUND = "background"


def dmc_domain(env) -> str | None:
    """The dm_control domain of a DeepMind Control env (a suite, DMC-Subtle or Distracting Control
    Suite task: ``reacher_subtle`` → reacher, ``dcs_walker_walk`` → walker); None for any other env."""
    from suites import distracting
    from suites.dmc import DMCEnv, parse_name
    from suites.dmc_subtle import SUBTLE_TASKS
    if not isinstance(env, DMCEnv):
        return None
    if env.task in SUBTLE_TASKS:
        return SUBTLE_TASKS[env.task][0]
    name = env.task[len(distracting.PREFIX):] if env.task.startswith(distracting.PREFIX) else env.task
    parsed = parse_name(name)
    return parsed[0] if parsed else None


def geom_regions(model, domain: str) -> tuple[tuple[str, ...], np.ndarray]:
    r"""The regions of a DMC scene and the region of each geom.

    reacher: target = the geom ``target`` (a geom of the world body, which the task moves and sizes
    at each episode start; DMC-Subtle's reacher_subtle only sets the task's target size, 0.015 → 0.005,
    and keeps every name), arm = the geoms of the bodies arm, hand and finger, background = the other
    geoms (ground, walls, and ``root``, the world's cylinder the arm turns on).
    cartpole: pole = the geom of the body ``pole_1`` (cartpole_swingup_subtle thins it 20×: about a
    tenth of a pixel wide at 64×64, which only a supersampled coverage resolves), cart = the cart's
    geom, background = the world's floor and rails.
    Any other domain: bodies = the geoms of every body but the world (what moves: the agent, and
    objects such as ball_in_cup's ball), background = the world body's geoms.
    Pixels that no geom covers (the skybox) are background too (``region_labels``).

    Args:
        model: the physics' ``mjModel`` (``physics.model``).
        domain: the dm_control domain (``dmc_domain``).
    Returns:
        names (R,), the last one "background"; region (ngeom,) int64, each geom's index into names.
    """
    body = np.asarray(model.geom_bodyid, np.int64)  # (ngeom,)
    if domain == "cartpole":
        try:
            ids = [model.name2id(name, "body") for _, name in CARTPOLE_BODIES]
        except Exception as exc:  # dm_control's core.Error: the cartpole model changed
            raise ToolError(f"the cartpole model has no bodies {', '.join(n for _, n in CARTPOLE_BODIES)} ({exc})") from None
        region = np.full(body.shape, len(ids), np.int64)
        for index, body_id in enumerate(ids):
            region[body == body_id] = index
        return (*(name for name, _ in CARTPOLE_BODIES), BACKGROUND), region
    if domain != "reacher":
        return ("bodies", BACKGROUND), np.where(body != 0, 0, 1)
    try:
        target = model.name2id("target", "geom")
        arm = [model.name2id(name, "body") for name in REACHER_ARM]
    except Exception as exc:  # dm_control's core.Error: the reacher model changed
        raise ToolError(f"the reacher model has no geom 'target' or bodies {', '.join(REACHER_ARM)} ({exc})") from None
    region = np.where(np.isin(body, arm), 1, 2)
    region[target] = 0
    return ("target", "arm", BACKGROUND), region


def region_labels(segmentation: np.ndarray, geom_region: np.ndarray, background: int) -> np.ndarray:
    r"""The region of every pixel of a MuJoCo segmentation render.

        label(y, x) = region[id(y, x)]  where type(y, x) = mjOBJ_GEOM,  background elsewhere

    Args:
        segmentation: (h, w, 2) int, (object id, object type) per pixel, as
            ``physics.render(h, w, camera_id=..., segmentation=True)`` returns it ((−1, −1): no
            object, the skybox).
        geom_region: (ngeom,) int, each geom's region (``geom_regions``).
        background: the index of the background region.
    Returns:
        (h, w) int64.
    """
    ids, kinds = segmentation[..., 0], segmentation[..., 1]
    is_geom = (kinds == GEOM) & (ids >= 0) & (ids < len(geom_region))
    return np.where(is_geom, np.asarray(geom_region)[np.where(is_geom, ids, 0)], background).astype(np.int64)


def region_coverage(labels: np.ndarray, regions: int, supersample: int = 1) -> np.ndarray:
    r"""c_r(y, x): the share of observation pixel (y, x) in region r, from labels at K times its size.

        c_r(y, x) = (1 / K²) Σ_{a, b = 0 … K−1} [label(K y + a, K x + b) = r],   Σ_r c_r(y, x) = 1

    K = 1: 0 or 1, the plain segmentation. K > 1 measures regions smaller than a pixel (reacher_subtle's
    target is about one 64 × 64 pixel across: a pixel is labelled target only where it covers the
    pixel's centre, in some frames none).

    Args:
        labels: (H·K, W·K) int in 0 … regions − 1 (``region_labels``).
        regions: R.
        supersample: K.
    Returns:
        (R, H, W) float32.
    """
    high, wide = labels.shape
    assert high % supersample == 0 and wide % supersample == 0, f"labels {labels.shape} are not {supersample}× a size"
    onehot = labels[None] == np.arange(regions)[:, None, None]  # (R, H·K, W·K)
    blocks = onehot.reshape(regions, high // supersample, supersample, wide // supersample, supersample)
    return blocks.mean(axis=(2, 4), dtype=np.float64).astype(np.float32)


class Segmenter:
    r"""The region coverage of a DMC env's current state, seen as its observation is: the env's own
    camera (``DMCEnv._camera``), the observation's size, rendered ``supersample`` times larger.

        segmenter = Segmenter(env, supersample=1)   # ToolError where the env is no DMC env
        coverage = segmenter(env)                   # (R, H, W) float32, c_r of region_coverage

    Attributes:
        names: the regions (``geom_regions``); kind: "reacher", "cartpole" or "bodies".
    """

    def __init__(self, env, supersample: int = 1):
        domain = dmc_domain(env)
        if domain is None:
            raise ToolError(f"{getattr(env, 'task', type(env).__name__)} is not a DeepMind Control task")
        self.names, self.geom_region = geom_regions(env.physics.model, domain)
        self.kind = domain if domain in ("reacher", "cartpole") else "bodies"
        self.camera = env._camera  # the camera DMCEnv renders the observation with
        self.height, self.width = env.obs_space["image"][0][:2]
        self.supersample = int(supersample)
        frame = env.physics.model.vis.global_  # MuJoCo's offscreen framebuffer bounds every render
        if self.height * supersample > frame.offheight or self.width * supersample > frame.offwidth:
            raise ToolError(f"--seg-supersample {supersample}: a {self.height * supersample} × "
                            f"{self.width * supersample} render exceeds the model's offscreen framebuffer "
                            f"({frame.offheight} × {frame.offwidth})")

    @staticmethod
    def largest_supersample(env) -> int:
        """The largest K whose K-times render of the observation fits the offscreen framebuffer."""
        frame, (height, width) = env.physics.model.vis.global_, env.obs_space["image"][0][:2]
        return min(frame.offheight // height, frame.offwidth // width)

    def segmentation(self, env) -> np.ndarray:
        """(H·K, W·K, 2) int32 (object id, object type) of the current state."""
        return env.physics.render(self.height * self.supersample, self.width * self.supersample,
                                  camera_id=self.camera, segmentation=True)

    def __call__(self, env) -> np.ndarray:
        labels = region_labels(self.segmentation(env), self.geom_region, len(self.names) - 1)
        return region_coverage(labels, len(self.names), self.supersample)


def region_shares(score_map: np.ndarray, coverage: np.ndarray) -> dict:
    r"""Where one saliency map's mass lies, region by region.

        mass_r  = Σ_{y,x} S(y, x) c_r(y, x) / Σ_{y,x} S(y, x)    the share of the saliency mass
        area_r  = Σ_{y,x} c_r(y, x) / (H W)                       the share of the pixels
        ratio_r = mass_r / area_r                                 > 1: the map concentrates on r

    Σ_r mass_r = Σ_r area_r = 1; a uniform map has mass_r = area_r. A map without mass (S = 0
    everywhere) has no mass share (NaN), an empty region no ratio (NaN).

    Args:
        score_map: (H, W) S ≥ 0 at the observation's resolution (``upsample_scores``, zoom 1).
        coverage: (R, H, W) c_r (``region_coverage``).
    Returns:
        dict mass, area, ratio: (R,) float64 each.
    """
    assert score_map.shape == coverage.shape[1:], f"map {score_map.shape} and coverage {coverage.shape} do not fit"
    score = np.clip(np.asarray(score_map, np.float64), 0.0, None)
    cover = np.asarray(coverage, np.float64)
    total = score.sum()
    area = cover.sum(axis=(1, 2)) / score.size
    mass = (cover * score).sum(axis=(1, 2)) / total if total > 0 else np.full(len(cover), np.nan)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(area > 0, mass / np.where(area > 0, area, 1.0), np.nan)
    return {"mass": mass, "area": area, "ratio": ratio}


def mean_shares(shares: list[dict]) -> dict:
    r"""The shares over the kept frames t with mass (Σ S > 0), n of them:

        mass_r = (1/n) Σ_t mass_r(t),   area_r = (1/n) Σ_t area_r(t),   ratio_r = mass_r / area_r

    a ratio of the means: defined where a region is empty in some frames. Returns region_shares'
    dict, NaN everywhere when no frame has mass.
    """
    kept = [row for row in shares if np.isfinite(row["mass"]).all()]
    if not kept:
        nan = np.full(len(shares[0]["area"]), np.nan)
        return {"mass": nan, "area": nan.copy(), "ratio": nan.copy()}
    mass = np.mean([row["mass"] for row in kept], axis=0)
    area = np.mean([row["area"] for row in kept], axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(area > 0, mass / np.where(area > 0, area, 1.0), np.nan)
    return {"mass": mass, "area": area, "ratio": ratio}


def shares_json(names, shares: dict) -> dict:
    """{region: {mass, area, ratio}} with NaN as None (JSON's null)."""
    def number(value):
        return float(value) if np.isfinite(value) else None
    return {name: {key: number(shares[key][index]) for key in ("mass", "area", "ratio")}
            for index, name in enumerate(names)}


def region_table(names, rows: list[dict], means: dict) -> list[str]:
    """The lines of the printed table: one per kept frame and map, then the means; each region as
    mass share / area share = ratio. rows: dicts step, actor, critic (``region_shares``)."""
    def cell(shares, index):
        mass, area, ratio = (shares[key][index] for key in ("mass", "area", "ratio"))
        return f"{mass:9.2e}/{area:8.2e} = {ratio:6.2f}"
    lines = [f"{'':4} {'':6} " + " ".join(name.rjust(27) for name in names)]
    for label, entries in [(f"{row['step']:4d}", row) for row in rows] + [("mean", means)]:
        for name in ("actor", "critic"):
            lines.append(f"{label} {name:6} " + " ".join(cell(entries[name], k) for k in range(len(names))))
    return lines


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
    parser.add_argument("--json", default=None,
                        help="also write the numbers (per frame: peaks and, on DMC tasks, the region shares) "
                             "to this .json file")
    parser.add_argument("--seg-supersample", type=int, default=DEFAULT_SUPERSAMPLE, metavar="K",
                        help="DMC tasks: render the segmentation K times the observation's size and count each "
                             f"pixel's share of a region (default {DEFAULT_SUPERSAMPLE}, or the largest K the "
                             "model's offscreen framebuffer fits: reacher_subtle's target is about one pixel "
                             "at 64×64; 1: the plain segmentation at its size)")
    return parser


def check_args(args) -> None:
    for name in ("frames", "stride", "zoom", "chunk", "dpi", "seg_supersample"):
        if getattr(args, name) < 1:
            raise ToolError(f"--{name.replace('_', '-')} must be a positive integer, got {getattr(args, name)}")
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
    json_out = None if args.json is None else _run.check_out(args.json, path, (".json",), option="--json")
    cfg = _run.read_config(path)
    if cfg.obs != "pixels":
        raise ToolError(f"{path}: an --obs {cfg.obs} run; saliency perturbs images: give a pixel run (--obs pixels)")
    run = _run.load_run(path, args.device, cfg)
    agent, device = run.agent, run.device
    seed = cfg.seed if args.seed is None else args.seed
    torch.manual_seed(seed)  # the posterior samples of the episode

    env = _run.make_env(cfg, seed)
    try:
        segmenter = None
        if dmc_domain(env) is not None:
            supersample = args.seg_supersample
            if supersample == DEFAULT_SUPERSAMPLE:  # the default: as much of it as the framebuffer fits
                supersample = max(1, min(supersample, Segmenter.largest_supersample(env)))
            segmenter = Segmenter(env, supersample)
        steps, episode_return = greedy_episode(agent, env, device, segmenter)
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
    centres = grid_centres(height, args.stride), grid_centres(width, args.stride)
    rows, records = [], []
    for index in kept_frames(len(steps), args.frames):
        step = steps[index]
        actor, critic = saliency_scores(agent, step["image"], step["state"], step["is_first"], masks,
                                        args.sigma, uniforms, args.chunk)
        rows.append({"step": index, "image": step["image"].cpu().numpy(), "actor": actor, "critic": critic})
        record = {"step": index}
        for name, scores in (("actor", actor), ("critic", critic)):
            r, c = divmod(int(scores.argmax()), cols)
            record[name] = {"max": float(scores.max()), "peak": [float(centres[0][r]), float(centres[1][c])]}
            if segmenter is not None:
                rows[-1][f"{name}_shares"] = region_shares(upsample_scores(scores, (height, width), args.stride, 1),
                                                           step["regions"])
        records.append(record)
        where = [f"(y {record[name]['peak'][0]:.1f}, x {record[name]['peak'][1]:.1f})" for name in ("actor", "critic")]
        print(f"step {index:4d}: actor S_π max {float(actor.max()):.3g} at {where[0]}, "
              f"critic S_V max {float(critic.max()):.3g} at {where[1]}")

    summary = None
    if segmenter is None:
        note = f"no region shares: {cfg.task} is not a DeepMind Control task (no dm_control scene to segment)"
        print(note)
    else:
        note = None
        names = segmenter.names
        shares = [{name: row[f"{name}_shares"] for name in ("actor", "critic")} for row in rows]
        means = {name: mean_shares([frame[name] for frame in shares]) for name in ("actor", "critic")}
        print(f"region shares ({segmenter.kind} segmentation, {segmenter.supersample}× supersampled): "
              f"mass share / area share = ratio (> 1: the map concentrates there)")
        for line in region_table(names, [{"step": row["step"], **frame} for row, frame in zip(rows, shares)], means):
            print(line)
        for record, frame in zip(records, shares):
            for name in ("actor", "critic"):
                record[name]["regions"] = shares_json(names, frame[name])
        summary = {"segmentation": segmenter.kind, "names": list(names), "supersample": segmenter.supersample,
                   "camera": int(segmenter.camera),
                   "mean": {name: shares_json(names, means[name]) for name in ("actor", "critic")}}

    noise = f"{args.samples} shared noise draws" if args.samples else "posterior mode"
    title = (f"{cfg.task}, rep_loss {cfg.rep_loss}, {int(agent.updates):,} updates — saliency, "
             f"patch {args.patch:g}, blur {args.sigma:g}, stride {args.stride}, {noise}")
    _run.save_figure(draw(rows, title, args.stride, args.zoom), out, args.dpi)
    print(f"wrote {out}")
    if json_out is not None:
        result = {"run": str(path), "task": cfg.task, "rep_loss": cfg.rep_loss, "updates": int(agent.updates),
                  "seed": seed, "observations": len(steps), "return": episode_return, "picture": str(out),
                  "settings": {name: getattr(args, name) for name in ("frames", "patch", "sigma", "stride", "samples")},
                  "frames": records, "regions": summary, "regions_note": note}
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(result, indent=1) + "\n")
        print(f"wrote {json_out}")
    return 0


if __name__ == "__main__":
    sys.exit(_common.run_tool(main))
