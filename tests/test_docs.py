"""The docs name only what exists: every `module.name` and `test_file.test_name` on
docs/method.md resolves, and the README's relative links point at files of the repository; and
the figures they quote from a source file (docs/run_data, docs/data) are that file's values,
rounded once."""

import importlib
import json
import re
from decimal import ROUND_HALF_UP, Decimal
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def resolve(dotted: str):
    parts = dotted.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        for attr in parts[cut:]:
            obj = getattr(obj, attr)
        return obj
    raise ImportError(dotted)


def test_every_name_on_the_method_page_exists():
    text = (ROOT / "docs" / "method.md").read_text()
    names = set(re.findall(r"`([a-z_][a-z0-9_]*(?:\.[A-Za-z_][A-Za-z0-9_]*)+)`", text))
    names = {name for name in names if not name.endswith(".py")}
    assert len(names) > 40
    for name in sorted(names):
        if name.startswith("test_"):
            module, _, test = name.partition(".")
            source = (ROOT / "tests" / f"{module}.py").read_text()
            assert re.search(rf"^def {test}\(", source, re.M), f"docs/method.md names a missing test {name}"
        else:
            resolve(name)  # raises for a missing module or attribute


@pytest.mark.parametrize("page", ["README.md", *sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / "docs").glob("*.md"))])
def test_relative_links_point_at_files(page):
    text = (ROOT / page).read_text()
    for target in re.findall(r"\]\(([^)#:\s]+)(?:#[^)]*)?\)", text):
        assert (ROOT / page).parent.joinpath(target).exists(), f"{page} links to missing {target}"


# ------------------------------------------------------------------ figures against their sources
# A figure the docs quote from a file of docs/run_data is compared here with that file's value,
# rounded once (half away from zero) to the digits the doc writes.
RUN_DATA = ROOT / "docs" / "run_data"
SPEED_RUNS = RUN_DATA / "speed"


def page(name: str) -> str:
    """A doc page with its line breaks and runs of spaces as single spaces (prose wraps anywhere)."""
    return " ".join((ROOT / name).read_text().split())


def rounded(value: float, digits: int = 0) -> str:
    """``value`` rounded once to ``digits`` decimals, half away from zero, with thousands commas."""
    number = Decimal(repr(float(value))).quantize(Decimal(1).scaleb(-digits), ROUND_HALF_UP)
    return f"{number:,}"


def bench_run(folder: str) -> dict:
    """The split of a whole run, ``tools/bench.py --run``: its bench_run.json."""
    return json.loads((SPEED_RUNS / folder / "bench_run.json").read_text())["run"]


def eval_returns(folder: Path) -> list:
    """The run's greedy evaluation returns in frame order, from its metrics.jsonl."""
    records = [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines() if line.strip()]
    return [record["eval/return"] for record in sorted(records, key=lambda r: r["step"]) if "eval/return" in record]


# The cpu recipe's whole runs (docs/results.md's table, docs/speed.md's split): label → run folder.
CPU_RECIPE_RUNS = {
    "walker_stand": "walker_stand-pixels-small-r2-cpu-bf16host-2threads-shadow1024",
    "cartpole_swingup (first runs of the recipe on it), seed 0":
        "cartpole_swingup-pixels-small-r2-cpu-bf16host-2threads-shadow1024",
    "cartpole_swingup, seed 100": "cartpole_swingup-pixels-small-r2-cpu-bf16host-2threads-shadow1024-seed100",
    "walker_stand, float32 (`--no-amp`)": "walker_stand-pixels-small-r2-cpu-fp32-2threads-shadow1024",
}
BEFORE = "walker_stand-pixels-small-r2-cpu-bf16host"  # one thread, dm_control's 2048² shadow map


def test_the_cpu_recipe_table_of_results_md_is_its_run_data():
    text = page("docs/results.md")
    for label, folder in CPU_RECIPE_RUNS.items():
        run = bench_run(folder)
        returns = " / ".join(rounded(value) for value in eval_returns(SPEED_RUNS / folder))
        row = (f"| {label} | {rounded(run['total_s'] / 60, 1)} min | {rounded(run['update']['s'])} s | "
               f"{rounded(run['evaluate']['s'])} s | {returns} |")
        assert row in text, f"docs/results.md: the row of {label} should read {row}"
    before = bench_run(BEFORE)
    assert (f"the same walker_stand run took {rounded(before['total_s'] / 60, 1)} minutes there (one thread, "
            f"updates {rounded(before['update']['s'])} s) and evaluated "
            + " / ".join(rounded(value) for value in eval_returns(SPEED_RUNS / BEFORE))) in text


def test_the_whole_run_split_of_speed_md_is_its_run_data():
    text = page("docs/speed.md")
    before, after = bench_run(BEFORE), bench_run(CPU_RECIPE_RUNS["walker_stand"])

    def wall(run, part, cpu_digits=0):  # "874 s (874)": wall-clock seconds (CPU seconds)
        return f"{rounded(run[part]['s'])} s ({rounded(run[part]['cpu_s'], cpu_digits)})"

    def each(run, part, digits=0, scale=1, unit="s"):
        return f"{rounded(run[part]['s'] / run[part]['calls'] * scale, digits)} {unit} each"

    def whole(run):
        return f"**{rounded(run['total_s'])} s ({rounded(run['total_s'] / 60, 1)} min)**"

    rows = [
        f"| updates | {before['update']['calls']:,} | {wall(before, 'update')}, {each(before, 'update', 2)} | "
        f"**{rounded(after['update']['s'])} s** ({rounded(after['update']['cpu_s'])}), {each(after, 'update', 2)} |",
        f"| acting (4 envs) | {before['act']['calls']:,} | {wall(before, 'act')} | {wall(after, 'act')} |",
        f"| env steps (4 envs) | {before['env_step']['calls']:,} | {wall(before, 'env_step', 1)}, "
        f"{each(before, 'env_step', 0, 1000, 'ms')} | {wall(after, 'env_step')}, {each(after, 'env_step', 0, 1000, 'ms')} |",
        f"| evaluation | {before['evaluate']['calls']} | {wall(before, 'evaluate')}, {each(before, 'evaluate')} | "
        f"{wall(after, 'evaluate')}, {each(after, 'evaluate')} |",
        f"| of which acting / env steps | {before['eval_act']['calls']:,} | {rounded(before['eval_act']['s'])} s / "
        f"{rounded(before['eval_env_step']['s'])} s | {rounded(after['eval_act']['s'])} s / "
        f"{rounded(after['eval_env_step']['s'])} s |",
        f"| the rest (start-up, replay, logging, checkpoints) | | {wall(before, 'other')} | {wall(after, 'other')} |",
        f"| **whole run** | | {whole(before)} | {whole(after)} |",
    ]
    for row in rows:
        assert row in text, f"docs/speed.md: a row of the whole run's split should read {row}"

    def arrows(folder):
        return " → ".join(rounded(value) for value in eval_returns(SPEED_RUNS / folder))

    assert f"before {arrows(BEFORE)}, after {arrows(CPU_RECIPE_RUNS['walker_stand'])}" in text
    seed0, seed100 = (CPU_RECIPE_RUNS[f"cartpole_swingup{label}"] for label in
                      (" (first runs of the recipe on it), seed 0", ", seed 100"))
    run = bench_run(seed0)
    assert (f"{rounded(run['total_s'])} s ({rounded(run['total_s'] / 60, 1)} min; updates {rounded(run['update']['s'])}"
            f" s, evaluations {rounded(run['evaluate']['s'])} s, its renders cheaper than walker's), evaluated "
            f"{arrows(seed0)}; seed 100 {rounded(bench_run(seed100)['total_s'])} s, {arrows(seed100)}") in text
    fp32 = CPU_RECIPE_RUNS["walker_stand, float32 (`--no-amp`)"]
    run = bench_run(fp32)
    assert (f"took {rounded(run['total_s'])} s ({rounded(run['total_s'] / 60, 1)} min; updates "
            f"{rounded(run['update']['s'])} s, {each(run, 'update', 2)}; evaluations {rounded(run['evaluate']['s'])} s) "
            f"and evaluated {arrows(fp32)}") in text


def test_the_readme_s_minutes_of_a_cpu_run_are_its_run_data():
    text = page("README.md")
    bf16, fp32 = (bench_run(CPU_RECIPE_RUNS[label]) for label in ("walker_stand", "walker_stand, float32 (`--no-amp`)"))
    assert (f"run took {rounded(bf16['total_s'] / 60, 1)} minutes alone on a 2-core AMD EPYC with bf16 units and "
            f"{rounded(fp32['total_s'] / 60, 1)} minutes in float32") in text


def test_the_cpu_recipe_s_prototype_freeze_is_the_share_of_a_run_s_updates():
    """`--pro-freeze N` freezes the prototypes for the first N - 1 updates (baselines/dreamerpro.py):
    the cpu recipe's 99 against the updates of whole cpu-recipe runs of 20k frames (bench_run.json)
    and 40k frames (the continuation's evaluation.json), the official 9,999 against the paper's
    252,500; docs/results.md and docs/experiments.md quote the same counts."""
    short = bench_run(CPU_RECIPE_RUNS["walker_stand"])["update"]["calls"]
    evaluation = json.loads((RUN_DATA / "longer" / "dreamerpro" / "walker_stand" / "seed200" / "evaluation.json")
                            .read_text())
    assert evaluation["frames"] == 40_000
    long = evaluation["updates"]
    assert (f"the first 99 updates frozen, `baselines/dreamerpro.py`: {rounded(100 * 99 / short)} % of a 20k-frame "
            f"run's {short:,} updates, {rounded(100 * 99 / long)} % of a 40k-frame run's {long:,}, where the paper's "
            f"9,999 are {rounded(100 * 9_999 / 252_500)} % of its 252,500") in page("docs/results.md")
    text = page("docs/experiments.md")
    assert (f"the first 99 updates ({rounded(100 * 99 / long)} % of a {long:,}-update, 40k-frame run; "
            f"{rounded(100 * 99 / short)} % of a 20k-frame one's {short:,})") in text
    assert f"cpu-scale run ({short:,} updates)" in text and f"At 20k frames ({short:,} updates)" in text
    assert "first 9,999 updates" in text and "first 10,000 updates" not in text


def test_the_published_cartpole_balance_curve_is_quoted_from_the_reference_curves():
    rows = [line.split(",") for line in (ROOT / "docs" / "data" / "reference_curves.csv").read_text().splitlines()]
    curve = {int(row[3]): float(row[4]) for row in rows[1:] if row[:3] == ["dmc_proprio", "dreamerv3", "cartpole_balance"]}
    first = min(frames for frames, value in curve.items() if value > 700)
    before = max(frames for frames in curve if frames < first)
    assert (f"DreamerV3's curve is {rounded(curve[before])} at {before // 1000}k frames, first above 700 at "
            f"{first // 1000}k with {rounded(curve[first])}") in page("docs/results.md")


def test_every_fast_form_is_listed_among_the_deviations():
    """docs/deviations.md names each exact speed rewrite of fast/ by its `fast.names()` name."""
    import fast

    text = (ROOT / "docs" / "deviations.md").read_text()
    missing = [name for name in fast.names() if f"`{name}`" not in text]
    assert not missing, f"docs/deviations.md does not list the fast forms {missing}"


SUBTLE = ROOT / "docs" / "run_data" / "experiments" / "cpu" / "subtle"
SALIENCY = ROOT / "docs" / "run_data" / "experiments" / "cpu" / "saliency"


def test_the_subtle_pilot_s_figures_are_its_run_data():
    """docs/results.md and docs/experiments.md quote the reacher_subtle pilot's evaluations, its
    final checkpoints' 20-episode returns and the saliency maps' region shares from the files."""
    results, experiments = page("docs/results.md"), page("docs/experiments.md")
    labels = {"r2": ("R2-Dreamer", "R2-Dreamer"), "dreamer": ("decoder", "DreamerV3 (decoder)")}
    for arm, (short, long) in labels.items():
        run = SUBTLE / arm / "reacher_subtle" / "seed0"
        curve = " → ".join(f"{value:.1f}".removesuffix(".0") for value in eval_returns(run))
        assert f"| {long} | {curve} |" in experiments and curve in results, (arm, curve)
        final = json.loads((run / "evaluation.json").read_text())
        assert final["episodes"] == 20 and f"| {long} | {curve} | {final['return']:.1f} " in experiments
        assert f"{final['return']:.1f} ([" in results or f"{final['return']:.1f} (95 % interval [" in results
        shares = json.loads((SALIENCY / arm / "reacher_subtle" / "seed0.json").read_text())["regions"]["mean"]
        for kind in ("actor", "critic"):
            cells = " | ".join(f"{shares[kind][name]['mass']:.2g} (×{shares[kind][name]['ratio']:.2g})"
                               for name in ("target", "arm", "background"))
            assert f"| {short} | {kind} | {cells} |" in results, (arm, kind, cells)


def test_the_cartpole_subtle_pilot_s_curves_are_its_run_data():
    results, experiments = page("docs/results.md"), page("docs/experiments.md")
    for arm, label in (("r2", "R2-Dreamer"), ("dreamer", "the decoder")):
        run = ROOT / "docs" / "run_data" / "pilots" / "cartpole_swingup_subtle" / arm / "seed0"
        curve = " → ".join(rounded(value, 1).removesuffix(".0") for value in eval_returns(run))
        assert f"{label} {curve}" in experiments and f"{label} {curve}" in results, (arm, curve)


def test_the_cartpole_subtle_runs_figures_are_their_run_data():
    """docs/results.md's cartpole_swingup_subtle table quotes every finished run in run_data (its
    evaluations, its final checkpoint's 20 episodes); the README quotes the report built from them
    (the next test)."""
    results = page("docs/results.md")
    labels = {"r2": "R2-Dreamer", "dreamer": "decoder"}
    runs = sorted(SUBTLE.glob("*/cartpole_swingup_subtle/seed*"))
    assert {run.parts[-3] for run in runs} == set(labels)
    for run in runs:
        arm, seed = run.parts[-3], int(run.name.removeprefix("seed"))
        curve = " → ".join(rounded(value, 1) if rounded(value, 1) != "0.0" else "0" for value in eval_returns(run))
        row = f"| {labels[arm]}, seed {seed} | {curve} | "
        assert row in results, row
        if not (run / "evaluation.json").exists():  # not re-evaluated yet: the table says so
            assert f"{row}not evaluated yet |" in results, row
            continue
        final = json.loads((run / "evaluation.json").read_text())
        low, high = (rounded(bound, 1) for bound in final["return_ci95"])
        assert final["episodes"] == 20 and final["frames"] == 50_000
        row += f"{rounded(final['return'], 1)} (std {rounded(final['return_std'], 1)}; 95 % interval [{low}, {high}]) |"
        assert row in results, row


def rebuilt_report(capsys, out: Path, experiment: str, *flags: str) -> str:
    """`tools/experiments.py report EXPERIMENT --scale cpu` built afresh from docs/run_data into ``out``."""
    from tools import experiments
    args = ["report", experiment, "--scale", "cpu", "--root", str(RUN_DATA / "experiments"), *flags, "--out", str(out)]
    code = experiments._common.run_tool(experiments.main, args)
    capsys.readouterr()
    assert code == 0
    return (out / f"{experiment}.md").read_text()


def test_the_subtle_report_is_rebuilt_from_run_data_and_quoted_by_the_docs(tmp_path, capsys):
    """docs/reports/cpu/subtle is what `tools/experiments.py report subtle` builds from run_data
    today (every table line), and docs/results.md and the README quote its IQM of each arm and its
    P(R2 > decoder), each with its interval, as the report prints them."""
    report = rebuilt_report(capsys, tmp_path, "subtle", "--tasks", "cartpole_swingup_subtle")
    fresh = [line for line in report.splitlines() if line.startswith("| ")]
    committed = (ROOT / "docs" / "reports" / "cpu" / "subtle" / "subtle.md").read_text().splitlines()
    assert fresh == [line for line in committed if line.startswith("| ")]
    cells = [[cell.strip() for cell in line.strip("|").split("|")] for line in fresh]
    iqm = {row[0]: row[3] for row in cells if len(row) == 7 and row[0] in ("R2-Dreamer", "DreamerV3 (decoder)")}
    chance = [row[3] for row in cells if row[:2] == ["R2-Dreamer", "DreamerV3 (decoder)"]]
    assert len(iqm) == 2 and len(chance) == 1
    results, readme = page("docs/results.md"), page("README.md")
    for figure in (*iqm.values(), *chance):
        assert figure in results and figure in readme, figure


def test_the_saliency_report_is_rebuilt_from_run_data_and_quoted_by_results_md(tmp_path, capsys):
    """docs/reports/cpu/saliency's region shares are what `tools/experiments.py report saliency`
    builds from the pictures' numbers in run_data today, and docs/results.md quotes every
    cartpole_swingup_subtle row of them (each seed and each arm's mean)."""
    shares = lambda text: [line for line in text.splitlines() if line.startswith("| ") and "×" in line]  # noqa: E731
    fresh = rebuilt_report(capsys, tmp_path, "saliency")
    assert shares(fresh) == shares((ROOT / "docs" / "reports" / "cpu" / "saliency" / "saliency.md").read_text())
    cartpole = fresh.split("## cartpole_swingup_subtle")[1]
    results = page("docs/results.md")
    assert len(shares(cartpole)) >= 4  # both arms' seed 0 and their means at least
    for row in shares(cartpole):
        assert row in results, row
