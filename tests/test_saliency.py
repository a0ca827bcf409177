"""tools/saliency.py: the perturbation, the scores against a written-out perturbation loop on a
tiny agent, the shared posterior noise, the command's errors, and a tiny real run (slow)."""

import hashlib
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from agent import Agent
from baselines import representation_term
from tools import _common, saliency

ROOT = Path(__file__).resolve().parent.parent
TINY = dict(deter=16, hidden=8, stoch=4, classes=3, blocks=2, depth=2, units=8)


def tiny_agent(rep_loss="r2", size=16, seed=0):
    """A tiny agent that reacts to its image: the actor's and critic's output layers (initialised
    at or near zero) re-drawn, the posterior's output layer scaled up so that z_t follows e_t."""
    torch.manual_seed(seed)
    agent = Agent({"image": ((size, size, 3), np.uint8)}, 2, model={**TINY, "representation": representation_term(rep_loss)})
    with torch.no_grad():
        agent.behavior.actor.net[-1].weight.normal_(0.0, 1.0)
        critic = agent.behavior.critic.net[-1]  # logits peaked on the middle bins: values of order 1
        critic.weight.normal_(0.0, 2.0)
        critic.bias.copy_(-0.5 * ((torch.arange(critic.bias.shape[0]) - critic.bias.shape[0] // 2) / 4.0) ** 2)
        agent.world_model.rssm.posterior_net.net[-1].weight.mul_(100.0)
    return agent.eval()


def tiny_state(agent, seed=1):
    """A previous state (z_{t−1} one-hot, h_{t−1}, a_{t−1}) with values, and is_first False."""
    generator = torch.Generator().manual_seed(seed)
    rssm = agent.world_model.rssm
    stoch = torch.nn.functional.one_hot(torch.randint(0, rssm.classes, (1, rssm.stoch), generator=generator),
                                        rssm.classes).float()
    deter = torch.randn(1, rssm.deter, generator=generator)
    action = torch.rand(1, agent.action_dim, generator=generator) * 2 - 1
    return (stoch, deter, action), torch.tensor([False])


def tiny_image(size=16, seed=2):
    generator = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (size, size, 3), generator=generator, dtype=torch.uint8)


# ------------------------------------------------------------------------------ naive references
def mirror(index, size):
    """Written out: reflect at the edges, edge pixel repeated, as often as needed."""
    while index < 0 or index >= size:
        index = -index - 1 if index < 0 else 2 * size - 1 - index
    return index


def naive_blur(image, sigma):
    """Σ_k Σ_l w_k w_l o[y + k, x + l] pixel by pixel, w ∝ exp(−k²/(2σ²)) for |k| ≤ ⌊4σ + ½⌋."""
    image = np.asarray(image, np.float64)
    height, width, channels = image.shape
    radius = int(4 * sigma + 0.5)
    weights = [math.exp(-k * k / (2 * sigma * sigma)) for k in range(-radius, radius + 1)]
    total = sum(weights)
    weights = [w / total for w in weights]
    out = np.zeros_like(image)
    for y in range(height):
        for x in range(width):
            for c in range(channels):
                value = 0.0
                for a, wy in zip(range(-radius, radius + 1), weights):
                    for b, wx in zip(range(-radius, radius + 1), weights):
                        value += wy * wx * image[mirror(y + a, height), mirror(x + b, width), c]
                out[y, x, c] = value
    return out


@torch.no_grad()
def naive_scores(agent, image, state, is_first, stride, patch, sigma, seeds):
    """The perturbation loop of Greydanus et al. written out, one image at a time, through the shipped
    rssm.obs_step: the same noise for the clean and each perturbed image comes from reseeding torch
    before every call (the step's own Gumbel sample draws it); ``seeds`` None: the posterior's mode."""
    rssm, behavior = agent.world_model.rssm, agent.behavior
    height, width, _ = image.shape
    blurred = naive_blur(image.numpy(), sigma) if sigma > 0 else image.numpy().astype(np.float64)
    clean = image.numpy().astype(np.float64)

    def outputs(picture):
        results = []
        for seed in (seeds if seeds is not None else [None]):
            if seed is not None:
                torch.manual_seed(seed)
            embed = agent.world_model.encoder({"image": torch.tensor(picture, dtype=torch.float32)[None]})
            stoch, deter, logits = rssm.obs_step(*state[:2], state[2], embed, is_first)
            if seed is None:
                stoch = rssm.dist(logits).mode()
            feat = rssm.feature(stoch, deter)
            results.append((behavior.policy(feat).mean[0], behavior.value(feat).mean()[0]))
        return results

    reference = outputs(clean)
    actor, critic = [], []
    for row in range(math.ceil(height / stride)):
        for col in range(math.ceil(width / stride)):
            ci, cj = row * stride + (stride - 1) / 2, col * stride + (stride - 1) / 2
            phi = np.empty_like(clean)
            for y in range(height):
                for x in range(width):
                    m = math.exp(-((y - ci) ** 2 + (x - cj) ** 2) / (2 * patch * patch))
                    phi[y, x] = clean[y, x] * (1 - m) + blurred[y, x] * m
            scores = [(0.5 * float(((a0 - a1) ** 2).sum()), 0.5 * float((v0 - v1) ** 2))
                      for (a0, v0), (a1, v1) in zip(reference, outputs(phi))]
            actor.append(np.mean([s[0] for s in scores]))
            critic.append(np.mean([s[1] for s in scores]))
    return np.array(actor), np.array(critic)


# ------------------------------------------------------------------------------ perturbation
@pytest.mark.parametrize("shape,sigma", [((9, 7, 2), 1.0), ((5, 6, 1), 3.0)])  # σ = 3: R = 12 > the image
def test_gaussian_blur_matches_written_out_sum(shape, sigma):
    image = torch.rand(shape, generator=torch.Generator().manual_seed(0)) * 255
    np.testing.assert_allclose(saliency.gaussian_blur(image, sigma).numpy(), naive_blur(image.numpy(), sigma),
                               rtol=1e-12, atol=1e-9)
    assert torch.equal(saliency.gaussian_blur(image, 0.0), image.double())


def test_gaussian_blur_equals_scipy_reflect():
    ndimage = pytest.importorskip("scipy.ndimage")
    image = torch.rand(20, 17, 3, generator=torch.Generator().manual_seed(1)) * 255
    expected = ndimage.gaussian_filter(image.double().numpy(), sigma=(3.0, 3.0, 0.0), mode="reflect", truncate=4.0)
    np.testing.assert_allclose(saliency.gaussian_blur(image, 3.0).numpy(), expected, rtol=1e-10, atol=1e-8)


def test_masks_are_unit_gaussians_on_the_grid_in_row_major_order():
    masks = saliency.gaussian_masks(6, 8, 3, 1.5)  # centres 1, 4 (rows) × 1, 4, 7 (cols)
    assert masks.shape == (2 * 3, 6, 8)
    for index, (ci, cj) in enumerate([(r, c) for r in (1.0, 4.0) for c in (1.0, 4.0, 7.0)]):
        for y in range(6):
            for x in range(8):
                expected = math.exp(-((y - ci) ** 2 + (x - cj) ** 2) / (2 * 1.5 ** 2))
                assert masks[index, y, x].item() == pytest.approx(expected, rel=1e-12)
        assert masks[index, int(ci), int(cj)].item() == 1.0
    assert saliency.grid_centres(64, 2)[:3].tolist() == [0.5, 2.5, 4.5]


def test_perturb_is_the_blend_written_out():
    image, blurred = tiny_image(8).double(), torch.rand(8, 8, 3, dtype=torch.float64) * 255
    masks = torch.rand(3, 8, 8, dtype=torch.float64)
    out = saliency.perturb(image, blurred, masks)
    for p in range(3):
        for y in range(8):
            for x in range(8):
                m = masks[p, y, x]
                expected = image[y, x] * (1 - m) + blurred[y, x] * m
                torch.testing.assert_close(out[p, y, x], expected.float())


# ------------------------------------------------------------------------------ scores
def test_scores_match_the_perturbation_loop_with_shared_noise():
    agent = tiny_agent()
    state, is_first = tiny_state(agent)
    image = tiny_image()
    seeds = [11, 12, 13]
    rssm = agent.world_model.rssm
    uniforms = []
    for seed in seeds:  # what obs_step's sample draws right after torch.manual_seed(seed)
        torch.manual_seed(seed)
        uniforms.append(torch.rand(1, rssm.stoch, rssm.classes)[0])
    actor, critic = saliency.saliency_scores(agent, image, state, is_first, saliency.gaussian_masks(16, 16, 4, 2.0),
                                             1.0, torch.stack(uniforms), chunk=5)
    naive_actor, naive_critic = naive_scores(agent, image, state, is_first, 4, 2.0, 1.0, seeds)
    np.testing.assert_allclose(actor.numpy(), naive_actor, rtol=1e-4, atol=1e-9)
    np.testing.assert_allclose(critic.numpy(), naive_critic, rtol=1e-4, atol=1e-9)
    assert (naive_actor > 0).any() and (naive_critic > 0).any(), "the tiny agent must react to some patch"


def test_scores_match_the_perturbation_loop_with_the_posterior_mode():
    agent = tiny_agent(seed=3)
    state, is_first = tiny_state(agent, seed=4)
    image = tiny_image(seed=5)
    actor, critic = saliency.saliency_scores(agent, image, state, is_first, saliency.gaussian_masks(16, 16, 4, 3.0),
                                             1.0, None)
    naive_actor, naive_critic = naive_scores(agent, image, state, is_first, 4, 3.0, 1.0, None)
    np.testing.assert_allclose(actor.numpy(), naive_actor, rtol=1e-4, atol=1e-9)
    np.testing.assert_allclose(critic.numpy(), naive_critic, rtol=1e-4, atol=1e-9)


def test_an_unchanged_image_scores_zero_only_with_shared_noise():
    agent = tiny_agent(seed=6)
    state, is_first = tiny_state(agent, seed=7)
    image = tiny_image(seed=8)
    uniforms = saliency.gumbel_uniforms(4, agent.world_model.rssm.stoch, agent.world_model.rssm.classes,
                                        torch.Generator().manual_seed(0))
    # σ = 0: blur(o) = o, so every Φ(o, i, j) is o itself.
    actor, critic = saliency.saliency_scores(agent, image, state, is_first, saliency.gaussian_masks(16, 16, 4, 2.0),
                                             0.0, uniforms)
    assert actor.abs().max() < 1e-10 and critic.abs().max() < 1e-10
    # Fresh noise for each copy (obs_step's own sample) moves z_t for the very same image.
    images = image.float()[None].expand(64, -1, -1, -1)
    stoch, deter, action = state
    embed = agent.world_model.encoder({"image": images})
    z, _, _ = agent.world_model.rssm.obs_step(stoch.expand(64, -1, -1), deter.expand(64, -1),
                                              action.expand(64, -1), embed, is_first.expand(64))
    assert not torch.equal(z, z[:1].expand_as(z))


@pytest.mark.parametrize("rep_loss", ["r2", "dreamer", "infonce", "dreamerpro"])
def test_scores_for_every_rep_loss(rep_loss):
    agent = tiny_agent(rep_loss, size=32)
    state, is_first = tiny_state(agent)
    actor, critic = saliency.saliency_scores(agent, tiny_image(32), state, is_first,
                                             saliency.gaussian_masks(32, 32, 8, 3.0), 2.0,
                                             saliency.gumbel_uniforms(2, 4, 3))
    assert actor.shape == critic.shape == (16,)
    assert torch.isfinite(actor).all() and torch.isfinite(critic).all() and (actor >= 0).all()


class FlippedImageEnv:
    """Three steps of random images handed out as MuJoCo hands them: rows flipped (negative strides)."""

    def __init__(self):
        self.generator = np.random.default_rng(0)
        self.count = 0
        self.actions = []

    def observation(self):
        image = self.generator.integers(0, 256, (16, 16, 3), dtype=np.uint8)[::-1]
        return {"image": image, "reward": np.float32(self.count), "is_first": self.count == 0,
                "is_last": self.count == 3, "is_terminal": False}

    def reset(self):
        self.count = 0
        return self.observation()

    def step(self, action):
        self.actions.append(np.array(action))
        self.count += 1
        return self.observation()

    def close(self):
        pass


def test_greedy_episode_keeps_each_observation_with_the_state_before_it():
    agent = tiny_agent(seed=9)
    env = FlippedImageEnv()
    torch.manual_seed(0)
    steps, total = saliency.greedy_episode(agent, env, torch.device("cpu"))
    assert len(steps) == 4 and total == 1 + 2 + 3 and len(env.actions) == 3
    assert [bool(step["is_first"]) for step in steps] == [True, False, False, False]
    assert all(not step["state"][0].any() and not step["state"][1].any() for step in steps[:1])  # zero start
    torch.manual_seed(0)  # replay the same acting by hand: each kept state is what act() returned before
    state = agent.initial_state(1)
    for index, step in enumerate(steps):
        for kept, expected in zip(step["state"], state):
            torch.testing.assert_close(kept, expected)
        action, state = agent.act({"image": step["image"][None], "is_first": step["is_first"]}, state, explore=False)
        if index < 3:
            np.testing.assert_allclose(env.actions[index], action[0].numpy())


def test_kept_frames_and_upsampling_put_each_score_on_its_centre():
    assert saliency.kept_frames(100, 4) == [12, 37, 62, 87]
    assert saliency.kept_frames(3, 5) == [0, 1, 2]
    scores = torch.zeros(4 * 4)
    scores[1 * 4 + 2] = 1.0  # cell (1, 2) of a 16 × 16 image at stride 4: centre (5.5, 9.5)
    big = saliency.upsample_scores(scores, (16, 16), 4, 2)  # (32, 32)
    rows, cols = np.nonzero(big == big.max())
    assert big.shape == (32, 32)
    assert rows.mean() == pytest.approx(5.5 * 2 + 0.5) and cols.mean() == pytest.approx(9.5 * 2 + 0.5)


# ------------------------------------------------------------------------------ the command
def run_main(argv, capsys):
    code = _common.run_tool(saliency.main, argv)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def write_config(folder, **config):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "config.json").write_text(json.dumps({"task": "synthetic_dot", **config}))


def test_errors_are_one_line_and_exit_code_2(tmp_path, capsys):
    cases = []
    cases.append(([str(tmp_path / "missing")], "no such folder"))
    (tmp_path / "empty").mkdir()
    cases.append(([str(tmp_path / "empty")], "not a run folder (no config.json"))
    write_config(tmp_path / "nockpt", obs="pixels")
    cases.append(([str(tmp_path / "nockpt")], "no checkpoint.pt"))
    write_config(tmp_path / "state", obs="state")
    (tmp_path / "state" / "checkpoint.pt").write_bytes(b"")
    cases.append(([str(tmp_path / "state")], "--obs state run"))
    write_config(tmp_path / "broken", obs="pixels")
    (tmp_path / "broken" / "checkpoint.pt").write_bytes(b"not a checkpoint")
    cases.append(([str(tmp_path / "broken"), "--out", str(tmp_path / "s.png")], "not a readable checkpoint"))
    cases.append(([str(tmp_path / "broken"), "--out", str(tmp_path / "broken" / "s.png")], "inside the run folder"))
    cases.append(([str(tmp_path / "broken"), "--stride", "0"], "--stride must be a positive integer"))
    cases.append(([str(tmp_path / "broken"), "--bogus"], "unrecognized arguments"))
    for argv, message in cases:
        code, out, err = run_main(argv, capsys)
        assert code == 2, (argv, err)
        assert err.startswith("error: ") and err.count("\n") == 1 and message in err, (argv, err)
    assert not (tmp_path / "s.png").exists() and not (tmp_path / "broken" / "s.png").exists()


def test_help_smoke():
    result = subprocess.run([sys.executable, "tools/saliency.py", "--help"], cwd=ROOT, capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 0 and "--patch" in result.stdout and "--samples" in result.stdout


# ------------------------------------------------------------------------------ a tiny real run
def folder_digest(folder):
    """Every file under the folder: name → (size, mtime, sha256)."""
    digest = {}
    for path in sorted(Path(folder).rglob("*")):
        if path.is_file():
            stat = path.stat()
            digest[str(path.relative_to(folder))] = (stat.st_size, stat.st_mtime_ns,
                                                     hashlib.sha256(path.read_bytes()).hexdigest())
    return digest


def tiny_run(logdir, *flags):
    command = [sys.executable, "train.py", "--task", "synthetic_dot", "--size", "debug", "--envs", "1",
               "--steps", "120", "--eval-every", "120", "--eval-episodes", "1", "--batch-size", "2",
               "--batch-length", "8", "--train-ratio", "4", "--video-every", "0", "--device", "cpu",
               "--logdir", str(logdir), *flags]
    result = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=1800,
                            env={**os.environ, "PYTHONHASHSEED": "0"})
    assert result.returncode == 0, result.stderr[-2000:]
    return logdir


@pytest.mark.slow
def test_tiny_real_runs_r2_and_decoder(tmp_path):
    for rep_loss in ("r2", "dreamer"):
        run = tiny_run(tmp_path / rep_loss, "--rep-loss", rep_loss)
        before = folder_digest(run)
        out = tmp_path / f"saliency_{rep_loss}.png"
        result = subprocess.run([sys.executable, "tools/saliency.py", str(run), "--out", str(out), "--frames", "2",
                                 "--stride", "8", "--samples", "2"], cwd=ROOT, capture_output=True, text=True,
                                timeout=1200)
        assert result.returncode == 0, result.stderr[-2000:]
        lines = result.stdout.splitlines()
        assert f"rep_loss {rep_loss}" in lines[0] and "greedy episode (seed 0): 51 observations" in lines[0]
        assert sum(line.startswith("step ") for line in lines) == 2 and lines[-1] == f"wrote {out}"
        assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert folder_digest(run) == before, "the tool changed the run folder"


# ------------------------------------------------------------------------------ regions
def hand_regions():
    """A 4 × 4 labelling: target (0) the top-left pixel, arm (1) the rest of the top row, background (2)."""
    labels = np.full((4, 4), 2)
    labels[0, 0] = 0
    labels[0, 1:] = 1
    return labels, saliency.region_coverage(labels, 3)


def test_region_shares_of_hand_made_maps():
    labels, coverage = hand_regions()
    assert coverage.shape == (3, 4, 4) and np.array_equal(coverage.sum(0), np.ones((4, 4)))
    score = np.random.default_rng(0).random((4, 4))
    shares = saliency.region_shares(score, coverage)
    for region in range(3):  # the sums written out, pixel by pixel
        inside = sum(score[y, x] for y in range(4) for x in range(4) if labels[y, x] == region)
        assert shares["mass"][region] == pytest.approx(inside / score.sum(), rel=1e-12)
        assert shares["area"][region] == pytest.approx((labels == region).sum() / 16)
    assert shares["mass"].sum() == pytest.approx(1.0) and shares["area"].sum() == pytest.approx(1.0)
    np.testing.assert_allclose(shares["ratio"], shares["mass"] / shares["area"])
    on_target = saliency.region_shares(np.where(labels == 0, 3.0, 0.0), coverage)  # all the mass on the target
    np.testing.assert_allclose(on_target["mass"], [1.0, 0.0, 0.0])
    np.testing.assert_allclose(on_target["ratio"], [16.0, 0.0, 0.0])
    uniform = saliency.region_shares(np.full((4, 4), 0.7), coverage)
    np.testing.assert_allclose(uniform["mass"], uniform["area"])
    np.testing.assert_allclose(uniform["ratio"], 1.0)
    assert np.isnan(saliency.region_shares(np.zeros((4, 4)), coverage)["mass"]).all()  # no mass to share
    empty = saliency.region_shares(score, saliency.region_coverage(np.full((4, 4), 2), 3))
    assert np.isnan(empty["ratio"][:2]).all() and empty["ratio"][2] == pytest.approx(1.0)


def test_supersampled_coverage_counts_the_subpixels():
    labels = np.full((4, 4), 2)  # K = 2: observation pixel (0, 0) covers labels[0:2, 0:2]
    labels[0, 0] = 0  # a quarter of pixel (0, 0) is target
    labels[0:2, 2:4] = 1  # pixel (0, 1) is all arm
    labels[3, 3] = 1  # a quarter of pixel (1, 1) is arm
    coverage = saliency.region_coverage(labels, 3, supersample=2)
    assert coverage.shape == (3, 2, 2)
    np.testing.assert_allclose(coverage[0], [[0.25, 0.0], [0.0, 0.0]])
    np.testing.assert_allclose(coverage[1], [[0.0, 1.0], [0.0, 0.25]])
    np.testing.assert_allclose(coverage.sum(0), 1.0)
    shares = saliency.region_shares(np.array([[4.0, 0.0], [0.0, 0.0]]), coverage)
    np.testing.assert_allclose(shares["mass"], [0.25, 0.0, 0.75])
    np.testing.assert_allclose(shares["area"], [0.25 / 4, 1.25 / 4, 2.5 / 4])


def test_region_labels_take_geoms_only_and_the_skybox_is_background():
    geom_region = np.array([2, 0, 1, 1])  # geom 1 the target, geoms 2, 3 the arm
    ids = np.array([[1, 2, 3], [0, -1, 2]])
    kinds = np.array([[saliency.GEOM] * 3, [saliency.GEOM, -1, 6]])  # −1: nothing (skybox); 6: a site
    labels = saliency.region_labels(np.stack([ids, kinds], -1), geom_region, 2)
    assert labels.tolist() == [[0, 1, 1], [2, 2, 2]]


def test_mean_shares_is_the_ratio_of_the_means_over_frames_with_mass():
    labels, coverage = hand_regions()
    first = saliency.region_shares(np.where(labels == 0, 1.0, 0.0), coverage)
    empty_target = saliency.region_coverage(np.where(labels == 0, 2, labels), 3)  # the target hidden
    second = saliency.region_shares(np.ones((4, 4)), empty_target)
    no_mass = saliency.region_shares(np.zeros((4, 4)), coverage)
    means = saliency.mean_shares([first, second, no_mass])
    np.testing.assert_allclose(means["mass"], (first["mass"] + second["mass"]) / 2)
    np.testing.assert_allclose(means["area"], (first["area"] + second["area"]) / 2)
    np.testing.assert_allclose(means["ratio"], means["mass"] / means["area"])
    assert means["ratio"][0] == pytest.approx(0.5 / (0.5 / 16))
    assert saliency.shares_json(("target", "arm", "background"), no_mass)["target"] == \
        {"mass": None, "area": 1 / 16, "ratio": None}  # NaN is JSON's null


def dmc_env(task, seed=0, size=64, episode_frames=1000):
    from suites import rendering
    rendering.select_backend()  # before dm_control imports MuJoCo, as envs.make_env does
    from suites.dmc import DMCEnv
    return DMCEnv(task, seed=seed, size=(size, size), episode_frames=episode_frames)


def test_reacher_segmentation_finds_target_and_arm_and_partitions_the_pixels():
    env = dmc_env("reacher_easy", seed=1)
    try:
        image = env.reset()["image"].astype(np.float64)
        segmenter = saliency.Segmenter(env)
        model = env.physics.model
        assert saliency.dmc_domain(env) == "reacher" and segmenter.kind == "reacher" and segmenter.camera == 0
        import mujoco
        assert saliency.GEOM == int(mujoco.mjtObj.mjOBJ_GEOM)
        assert segmenter.names == ("target", "arm", "background")
        region = {model.id2name(g, "geom"): int(segmenter.geom_region[g]) for g in range(model.ngeom)}
        assert region["target"] == 0 and region["arm"] == region["hand"] == region["finger"] == 1
        assert region["ground"] == region["root"] == region["wall_x"] == 2
        coverage = segmenter(env)
        assert coverage.shape == (3, 64, 64) and set(np.unique(coverage)) <= {0.0, 1.0}
        np.testing.assert_array_equal(coverage.sum(0), 1.0)  # every pixel in exactly one region
        target, arm, background = (coverage[k] == 1 for k in range(3))
        assert target.sum() > 10 and arm.sum() > 10 and background.sum() > 3000
        # The segmentation is the observation's picture: the target's pixels are red (material
        # 0.6, 0.3, 0.3), the arm's tan (0.7, 0.5, 0.3), the floor and walls blue (the grid, 0.3, 0.5, 0.7).
        red, green, blue = (image[..., c] for c in range(3))
        assert (red - green)[target].mean() > 60 and (green - blue)[target].mean() < 15
        assert (green - blue)[arm].mean() > 40 and (red - blue)[arm].mean() > 60
        assert (blue - red)[background].mean() > 40
        # Supersampled: the same regions, their areas within the pixels at their edges.
        fine = saliency.Segmenter(env, 4)(env)
        np.testing.assert_allclose(fine.sum(0), 1.0, atol=1e-6)
        assert abs(fine[0].sum() - target.sum()) < 0.25 * target.sum()
        with pytest.raises(_common.ToolError, match="offscreen framebuffer"):
            saliency.Segmenter(env, 8)  # 512 rows: more than reacher's 480
    finally:
        env.close()


def test_reacher_subtle_keeps_the_regions_and_its_target_is_about_a_pixel():
    env = dmc_env("reacher_subtle", seed=0)
    try:
        env.reset()
        segmenter = saliency.Segmenter(env, 4)
        assert saliency.dmc_domain(env) == "reacher" and segmenter.names == ("target", "arm", "background")
        assert env.physics.named.model.geom_size["target", 0] == pytest.approx(0.005)
        coverage = segmenter(env)
        assert 0.1 < coverage[0].sum() < 3.0  # the shrunk target: about one 64 × 64 pixel
        assert coverage[1].sum() > 10
    finally:
        env.close()


def test_cartpole_segmentation_finds_pole_and_cart_and_the_subtle_pole_is_a_sliver():
    areas = {}
    for task in ("cartpole_swingup", "cartpole_swingup_subtle"):
        env = dmc_env(task, seed=0)
        try:
            env.reset()
            for _ in range(15):  # tilt the pole: hanging straight down, the thin one falls between samples
                env.step(-np.ones(1, np.float32))
            segmenter = saliency.Segmenter(env, saliency.Segmenter.largest_supersample(env))
            model = env.physics.model
            assert saliency.dmc_domain(env) == "cartpole" and segmenter.kind == "cartpole"
            assert segmenter.names == ("pole", "cart", "background")
            region = {model.id2name(g, "geom"): int(segmenter.geom_region[g]) for g in range(model.ngeom)}
            assert region == {"pole_1": 0, "cart": 1, "floor": 2, "rail1": 2, "rail2": 2}
            coverage = segmenter(env)
            np.testing.assert_allclose(coverage.sum(0), 1.0, atol=1e-6)
            areas[task] = coverage[0].sum(), coverage[1].sum()
        finally:
            env.close()
    (pole, cart), (thin_pole, same_cart) = areas["cartpole_swingup"], areas["cartpole_swingup_subtle"]
    assert pole > 20 and cart > 20 and same_cart == pytest.approx(cart, rel=0.05)
    # The pole's radius is 20 times smaller: its area shrinks about as much (its length is kept),
    # to about one 64 × 64 pixel.
    assert 0.02 * pole < thin_pole < 0.1 * pole and 0.5 < thin_pole < 3.0


def test_other_dmc_tasks_split_bodies_from_the_world():
    env = dmc_env("walker_stand", seed=0)
    try:
        env.reset()
        segmenter = saliency.Segmenter(env)
        assert segmenter.kind == "bodies" and segmenter.names == ("bodies", "background")
        coverage = segmenter(env)
        assert coverage[0].sum() > 10 and coverage[1].sum() > 1000
        np.testing.assert_array_equal(coverage.sum(0), 1.0)
    finally:
        env.close()
    assert saliency.dmc_domain(FlippedImageEnv()) is None
    with pytest.raises(_common.ToolError, match="not a DeepMind Control task"):
        saliency.Segmenter(FlippedImageEnv())


def test_greedy_episode_segments_each_observation_at_its_own_state():
    agent = tiny_agent(seed=10, size=64)
    env = dmc_env("reacher_easy", seed=2, episode_frames=24)  # 12 steps
    segmenter = saliency.Segmenter(env)

    def segment(env):  # the tool's regions and, from the same physics state, the RGB picture
        return segmenter(env), env.physics.render(64, 64, camera_id=segmenter.camera)

    try:
        torch.manual_seed(0)
        steps, _ = saliency.greedy_episode(agent, env, torch.device("cpu"), segment)
    finally:
        env.close()
    assert len(steps) == 13
    arms = []
    for step in steps:
        coverage, picture = step["regions"]
        assert np.array_equal(picture, step["image"].numpy()), "segmented at another state than the observation's"
        image = step["image"].numpy().astype(np.float64)
        arm = coverage[1] == 1
        assert (image[..., 1] - image[..., 2])[arm].mean() > 40  # tan, as the arm is in this very frame
        arms.append(arm)
    assert any(not np.array_equal(arms[0], arm) for arm in arms[1:]), "the arm should move in the episode"


def fake_run(tmp_path, monkeypatch, task, agent, env, size=64):
    """A run folder whose checkpoint is never read: _run.load_run and _run.make_env give ``agent`` and ``env``."""
    write_config(tmp_path / "run", task=task, obs="pixels", image_size=size, seed=0)
    (tmp_path / "run" / "checkpoint.pt").write_bytes(b"")
    monkeypatch.setattr(saliency._run, "load_run",
                        lambda path, device, cfg: type("Run", (), {"agent": agent, "device": torch.device("cpu")}))
    monkeypatch.setattr(saliency._run, "make_env", lambda cfg, seed: env)
    return tmp_path / "run"


def test_the_command_prints_and_writes_the_region_shares(tmp_path, monkeypatch, capsys):
    run = fake_run(tmp_path, monkeypatch, "reacher_easy", tiny_agent(seed=11, size=64),
                   dmc_env("reacher_easy", seed=0, episode_frames=20))
    out, out_json = tmp_path / "s.png", tmp_path / "s.json"
    code, stdout, err = run_main([str(run), "--out", str(out), "--json", str(out_json), "--frames", "2",
                                  "--stride", "16", "--samples", "1", "--seg-supersample", "2"], capsys)
    assert code == 0, err
    result = json.loads(out_json.read_text())
    assert result["task"] == "reacher_easy" and result["observations"] == 11 and result["regions_note"] is None
    regions = result["regions"]
    assert regions["segmentation"] == "reacher" and regions["names"] == ["target", "arm", "background"]
    assert regions["supersample"] == 2 and [frame["step"] for frame in result["frames"]] == [2, 8]
    for frame in result["frames"]:
        for name in ("actor", "critic"):
            shares = frame[name]["regions"]
            assert sum(shares[region]["area"] for region in regions["names"]) == pytest.approx(1.0)
            if frame[name]["max"] > 0:
                assert sum(shares[region]["mass"] for region in regions["names"]) == pytest.approx(1.0)
    for name in ("actor", "critic"):
        mean = regions["mean"][name]["target"]
        assert mean["area"] == pytest.approx(np.mean([f[name]["regions"]["target"]["area"] for f in result["frames"]]))
    lines = stdout.splitlines()
    table = lines.index(next(line for line in lines if line.startswith("region shares (reacher")))
    assert lines[table + 1].split() == ["target", "arm", "background"]
    assert [line.split()[:2] for line in lines[table + 2:table + 8]] == [
        ["2", "actor"], ["2", "critic"], ["8", "actor"], ["8", "critic"], ["mean", "actor"], ["mean", "critic"]]
    assert lines[-2:] == [f"wrote {out}", f"wrote {out_json}"]


def test_a_task_without_mujoco_scene_gets_a_note_and_no_table(tmp_path, monkeypatch, capsys):
    run = fake_run(tmp_path, monkeypatch, "synthetic_dot", tiny_agent(seed=12), FlippedImageEnv(), size=16)
    out_json = tmp_path / "s.json"
    code, stdout, err = run_main([str(run), "--out", str(tmp_path / "s.png"), "--json", str(out_json),
                                  "--frames", "2", "--stride", "8", "--samples", "0"], capsys)
    assert code == 0, err
    result = json.loads(out_json.read_text())
    assert result["regions"] is None and "not a DeepMind Control task" in result["regions_note"]
    assert "no region shares: synthetic_dot is not a DeepMind Control task" in stdout
    assert "regions" not in result["frames"][0]["actor"] and "region shares (" not in stdout
    assert run_main([str(run), "--json", str(run / "s.json")], capsys)[2].startswith("error: --json")
    assert "--seg-supersample must be a positive integer" in run_main([str(run), "--seg-supersample", "0"], capsys)[2]
