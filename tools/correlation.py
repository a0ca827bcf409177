r"""The R2 collapse check of a trained run in one picture: the cross-correlation C of y = P f and e.

    python tools/correlation.py RUN_DIR --out corr.png [--batches 1]

R2-Dreamer's representation loss (paper §2, ``r2_loss.py``) drives the E × E cross-correlation of
the standardised projections y_t = P f_t and the (detached) encoder embeddings e_t towards the
identity:

    ŷ = (y − mean y) / (std y + 1e-8),  ê = (e − mean e) / (std e + 1e-8)   (over the N samples)
    C = ŷᵀ ê / N,    L_R2 = Σ_i (1 − C_ii)² + λ Σ_{i≠j} C_ij²

and the paper advises watching for collapse, the projections falling onto few directions. From
the run's checkpoint and its replay, this tool takes ``--batches`` batches of B × T slices
sampled as the agent trains on them (``Replay.sample``, ``Agent.split_sample``: the stored
context latent of position 0, a_{t−1} beside o_t), runs the encoder and the posterior
(``RSSM.observe``) and the projector, pools the N = batches·B·T rows and draws

    1. C as an image (−1 … 1, diverging colours): a healthy run has a bright diagonal;
    2. the histograms of diag(C) (→ 1) and of the off-diagonal entries (→ 0);
    3. the normalised singular values σ_k / Σσ of the centred y (and of e, for reference) with the
       effective rank exp(H(σ / Σσ)) (``r2_loss.effective_rank``): E when y is whitened, → 1
       when it collapses.

It prints diag mean, the off-diagonal mean square (the ``train/wm/r2/diag_mean`` and
``offdiag_sq`` metrics of training, on these samples) and the effective ranks. For independent
dimensions the off-diagonal mean square is about 1/N, the floor the printout names. Runs with a
projector only: ``--rep-loss r2`` and ``infonce`` (the decoder and DreamerPro baselines have none).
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

WITH_PROJECTOR = ("r2", "infonce")  # world_model.WorldModel builds P for these rep_loss values only


@torch.no_grad()
def replay_projections(agent, replay, batches: int, batch_size: int, length: int):
    r"""y = P f and e on ``batches`` replay batches, as the agent's update computes them (paper §2–3).

        sample B slices of T + 1 steps;  (z_0, h_0) the stored latent of position 0
        e_t = f_o(o_t);  (z_t, h_t) = RSSM.observe(z_0, h_0, a_{t−1}, e, is_first);  f_t = [z_t, h_t]
        y_t = P f_t

    Args:
        agent: ``agent.Agent`` with a projector.
        replay: ``replay.Replay`` holding at least T + 1 steps per env.
        batches, batch_size, length: how many batches of B slices of T steps.
    Returns:
        y (N, E), e (N, E) float32 on the CPU, N = batches · B · T.
    """
    world_model = agent.world_model
    device = next(agent.parameters()).device
    projections, embeds = [], []
    for _ in range(batches):
        sample = {name: value.to(device) for name, value in replay.sample(batch_size, length).items()}
        batch, stoch0, deter0 = agent.split_sample(sample)  # (B, T, ...), (B, S, K), (B, D)
        embed = world_model.encoder(batch)  # (B, T, E)
        post = world_model.rssm.observe(stoch0, deter0, batch["prev_action"], embed, batch["is_first"])
        feat = world_model.rssm.feature(post["stoch"], post["deter"])  # (B, T, F)
        projections.append(world_model.projector(feat).reshape(-1, embed.shape[-1]).float().cpu())
        embeds.append(embed.reshape(-1, embed.shape[-1]).float().cpu())
    return torch.cat(projections), torch.cat(embeds)


def singular_spectrum(x: torch.Tensor) -> torch.Tensor:
    r"""σ_k / Σσ, the normalised singular values of the centred (N, E) rows, largest first."""
    centred = x.double() - x.double().mean(0)
    singular = torch.linalg.svdvals(centred)
    return singular / singular.sum().clamp_min(1e-300)


def correlation_summary(projection: torch.Tensor, embed: torch.Tensor, lambd: float = 5e-4) -> dict:
    r"""C and the numbers of the collapse check (paper §2).

    Args:
        projection, embed: (N, E) y and e.
        lambd: λ of L_R2 (the run's ``r2_lambda``).
    Returns:
        dict of corr (E, E) numpy, diag (E,), offdiag (E² − E,) entries; diag_mean, offdiag_sq
        (mean of C_ij² over i ≠ j), loss (L_R2 on these samples), rank and embed_rank
        (effective ranks of y and e), spectrum and embed_spectrum (σ / Σσ), samples N.
    """
    from r2_loss import cross_correlation, effective_rank, redundancy_reduction_loss

    corr = cross_correlation(projection, embed)  # (E, E)
    size = corr.shape[0]
    off = ~torch.eye(size, dtype=torch.bool)
    loss, _ = redundancy_reduction_loss(projection, embed, lambd)
    diag, offdiag = torch.diagonal(corr), corr[off]
    return {
        "corr": corr.numpy(), "diag": diag.numpy(), "offdiag": offdiag.numpy(),
        "diag_mean": float(diag.mean()), "offdiag_sq": float(offdiag.square().mean()) if size > 1 else 0.0,
        "loss": float(loss), "rank": float(effective_rank(projection)), "embed_rank": float(effective_rank(embed)),
        "spectrum": singular_spectrum(projection).numpy(), "embed_spectrum": singular_spectrum(embed).numpy(),
        "samples": int(projection.shape[0]),
    }


def draw(summary: dict, title: str):
    """The three panels: C, the histograms of its entries, the singular-value spectra."""
    plt = _run.pyplot()
    fig, (ax_corr, ax_hist, ax_spec) = plt.subplots(1, 3, figsize=(12.0, 3.9),
                                                    gridspec_kw={"width_ratios": [1.15, 1, 1]})
    corr = summary["corr"]
    size = corr.shape[0]
    image = ax_corr.imshow(corr, cmap="RdBu_r", vmin=-1.0, vmax=1.0)
    ax_corr.set_title(f"C = ŷᵀê / N  ({size} × {size}, N = {summary['samples']:,})", fontsize=9)
    ax_corr.set_xlabel("e dimension j")
    ax_corr.set_ylabel("y = P f dimension i")
    fig.colorbar(image, ax=ax_corr, fraction=0.046, pad=0.04)

    bins = np.linspace(-1.0, 1.0, 81)
    ax_hist.hist(np.clip(summary["offdiag"], -1, 1), bins=bins, density=True, color="0.55",
                 label=f"off-diagonal C_ij, mean square {summary['offdiag_sq']:.2g}")
    ax_hist.hist(np.clip(summary["diag"], -1, 1), bins=bins, density=True, color="C3", alpha=0.75,
                 label=f"diagonal C_ii, mean {summary['diag_mean']:.3f}")
    ax_hist.set_yscale("log")
    ax_hist.set_xlim(-1, 1)
    ax_hist.set_xlabel("entry of C")
    ax_hist.set_ylabel("density")
    ax_hist.set_title("entries of C: diagonal → 1, off-diagonal → 0", fontsize=9)
    ax_hist.legend(fontsize=7, loc="upper left")

    # N centred rows span at most N − 1 directions: the singular values after that are rounding noise.
    shown = min(size, summary["samples"] - 1)
    ranks = np.arange(1, shown + 1)
    ax_spec.semilogy(ranks, summary["spectrum"][:shown], color="C0",
                     label=f"y = P f (effective rank {summary['rank']:.1f})")
    ax_spec.semilogy(ranks, summary["embed_spectrum"][:shown], color="0.5", ls="--",
                     label=f"e (effective rank {summary['embed_rank']:.1f})")
    ax_spec.set_xlabel("singular value index k" + (f" (the first N − 1 = {shown})" if shown < size else ""))
    ax_spec.set_ylabel("σ_k / Σσ (centred)")
    ax_spec.set_title(f"spectrum of y: effective rank {summary['rank']:.1f} of {size}", fontsize=9)
    ax_spec.legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    return fig


def build_parser():
    parser = _common.ArgumentParser(
        prog="python tools/correlation.py",
        description="The R2 collapse check (paper §2): the cross-correlation matrix C of y = P f and the encoder "
                    "embedding e on replay batches of a run, its entries and the singular-value spectrum of y. "
                    "Runs with a projector only (--rep-loss r2 or infonce).")
    parser.add_argument("run", metavar="RUN_DIR", help="a train.py run folder (config.json, checkpoint.pt, replay/)")
    parser.add_argument("--out", default="corr.png", help="the picture (.png, .pdf, .svg, .jpg; default corr.png)")
    parser.add_argument("--batches", type=int, default=1, help="replay batches pooled into C (default 1)")
    parser.add_argument("--batch-size", type=int, default=None, help="B slices per batch (default: the run's)")
    parser.add_argument("--batch-length", type=int, default=None, help="T steps per slice (default: the run's)")
    parser.add_argument("--replay-steps", type=int, default=100_000,
                        help="load only the newest steps of the replay, per env (0: all; default 100,000: "
                             "about 2 GB at the 12M size)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the replay sampling and the posterior (default 0)")
    parser.add_argument("--device", default="cpu", help="cpu (default), cuda, cuda:N or auto")
    parser.add_argument("--dpi", type=int, default=100, help="resolution of the picture (default 100)")
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    for name in ("batches", "batch_size", "batch_length", "dpi"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise ToolError(f"--{name.replace('_', '-')} must be a positive integer, got {value}")
    if args.replay_steps < 0:
        raise ToolError(f"--replay-steps must be 0 (all) or more, got {args.replay_steps}")
    path = _run.check_run_folder(args.run)
    out = _run.check_out(args.out, path)
    cfg = _run.read_config(path)
    if cfg.rep_loss not in WITH_PROJECTOR:
        raise ToolError(f"{path}: a --rep-loss {cfg.rep_loss} run has no projector P (only r2 and infonce runs "
                        "do): there is no y = P f to correlate with e")
    batch_size = args.batch_size or cfg.batch_size
    length = args.batch_length or cfg.batch_length
    if args.batches * batch_size * length < 2:
        raise ToolError("the correlation needs at least 2 samples: raise --batches, --batch-size or --batch-length")
    run = _run.load_run(path, args.device, cfg)
    if getattr(run.agent.world_model, "projector", None) is None:
        raise ToolError(f"{path}: the agent has no projector P: there is no y = P f to correlate with e")
    replay = _run.load_replay(run, max(args.replay_steps, length + 1) if args.replay_steps else 0, args.seed)
    if not replay.can_sample(length):
        raise ToolError(f"{path}: the replay holds {replay.size} steps per env; slices of --batch-length {length} "
                        f"need {length + 1}")
    torch.manual_seed(args.seed)  # the posterior samples (and the shifts of an --augment shift run)
    projection, embed = replay_projections(run.agent, replay, args.batches, batch_size, length)
    summary = correlation_summary(projection, embed, cfg.r2_lambda)
    size, count = projection.shape[1], summary["samples"]
    print(f"{path}: {cfg.task}, rep_loss {cfg.rep_loss}, {int(run.agent.updates)} updates; {args.batches} "
          f"batch(es) of {batch_size} × {length} from {len(replay):,} replay steps: N = {count:,}, E = {size}")
    print(f"diag mean       {summary['diag_mean']:.4f}   (→ 1)")
    print(f"off-diag mean²  {summary['offdiag_sq']:.4g}   (→ 0; 1/N = {1 / count:.2g} for uncorrelated dimensions)")
    print(f"L_R2            {summary['loss']:.4g}   (λ = {cfg.r2_lambda:g}, on these samples)")
    print(f"effective rank  {summary['rank']:.1f} of {size}   (y = P f; e: {summary['embed_rank']:.1f})")
    title = (f"{cfg.task}, rep_loss {cfg.rep_loss}, {int(run.agent.updates):,} updates — "
             f"diag mean {summary['diag_mean']:.3f}, off-diag mean² {summary['offdiag_sq']:.2g}, "
             f"effective rank {summary['rank']:.1f} / {size}")
    _run.save_figure(draw(summary, title), out, args.dpi)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(_common.run_tool(main))
