"""Evaluate learned policies and the experts on the paper's scenarios (SPEC §7 metrics).

Every policy flies the same seeded runs (run k of a scenario is fleet k of a batch built with
the same seed), so a table compares planners on identical initial conditions::

    from uav_env.eval.evaluate import evaluate
    from uav_env.learn.policies import load_policy
    ev = evaluate({"pso": "pso", "apf": "apf", "ppo": load_policy("runs/ppo/final_model.zip")},
                  scenarios=["fixed_target"], runs=20, seed=0, out="eval_results")
    print(ev.markdown)

Also :func:`comparison_callback`, the SB3 callback the training scripts use to evaluate the
model being trained against the PSO expert every few thousand steps.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from uav_env.batch import SCENARIOS
from uav_env.eval.experiments import (
    PAPER_FIGURES,
    Policy,
    RunMetrics,
    Trace,
    _ms,
    markdown_table,
    plot_scenario,
    run_metrics,
    simulate,
    summarise,
)

__all__ = [
    "CALIBRATION_BLOCK",
    "CALIBRATION_FACTORS",
    "CALIBRATION_RUNS",
    "CALIBRATION_SEED",
    "Calibration",
    "Evaluation",
    "SeedsEvaluation",
    "add_arguments",
    "available_experts",
    "calibrate_gain",
    "comparison_callback",
    "evaluate",
    "evaluate_grid",
    "evaluate_seeds",
    "final_errors",
    "grid_row",
    "main",
    "paired_difference",
    "run_cli",
    "summary_row",
]


def final_errors(tr: Trace) -> dict[str, float]:
    """Headline numbers of a trace, averaged over its runs.

    ``d_t_err`` = mean |D_T(T) − d_p| and ``d_i_err`` = mean |D_I(T) − d_ij| at the end, m;
    ``collisions`` = colliding pair-steps summed over runs; ``converged`` = fraction of runs
    with a convergence time (SPEC §7); ``t_c`` = mean convergence time of those, s.
    """
    m = run_metrics(tr)
    with np.errstate(invalid="ignore"):
        di = np.abs(tr.d_i[-1] - tr.desired_d_i[-1])
    return {
        "d_t_err": float(np.nanmean(np.abs(tr.d_t[-1] - tr.target_distance))),
        "d_i_err": float(np.nanmean(di)) if np.isfinite(di).any() else math.nan,
        "collisions": float(m.collisions.sum()),
        "converged": float(m.converged.mean()),
        "t_c": float(np.nanmean(m.t_c)) if m.converged.any() else math.nan,
    }


def summary_row(tr: Trace) -> dict[str, str]:
    """:func:`uav_env.eval.experiments.summarise` plus the mean final errors ``err D_T`` =
    |D_T − d_p| and ``err D_I`` = |D_I − d_ij| (what the learned-vs-PSO comparison is judged
    on)."""
    row = summarise(tr)
    err = final_errors(tr)
    out: dict[str, str] = {}
    for k, v in row.items():
        out[k] = v
        if k == "final D_I (m)":
            out["err D_T (m)"] = f"{err['d_t_err']:.4f}"
            out["err D_I (m)"] = f"{err['d_i_err']:.4f}"
    return out


@dataclass
class Evaluation:
    """Result of :func:`evaluate`: traces per scenario (in policy order) and the report."""

    traces: dict[str, list[Trace]]
    rows: dict[str, list[dict[str, str]]]
    markdown: str
    files: list[Path] = field(default_factory=list)
    wall_time: float = 0.0


def evaluate(
    policies: Mapping[str, str | Policy],
    scenarios: Sequence[str] = SCENARIOS,
    runs: int = 20,
    seed: int = 0,
    n_agents: int = 3,
    out: str | Path | None = None,
    figures: bool = True,
    num_threads: int | None = None,
    progress: Callable[[int], None] | None = None,
    title: str | None = None,
    **config: Any,
) -> Evaluation:
    """Fly every policy on every scenario for `runs` seeded runs; tabulate and plot.

    Args:
        policies: label → expert name (``"pso"``, ``"apf"``, ``"mpc"``) or a policy mapping
            observations (E, n, O) to actions (E, n, A), e.g. an
            :class:`~uav_env.learn.policies.SB3Policy`.
        scenarios: scenario names.
        runs, seed, n_agents: the runs; every policy sees the same initial conditions.
        out: directory for ``report.md`` and the figures (None: write nothing).
        figures: draw the distance-over-time and trajectory figures (all policies overlaid).
        progress: called with 1 after each simulated step (e.g. a tqdm bar's ``update``).
        **config: scenario overrides, the same for every policy.
    """
    t0 = time.perf_counter()
    traces: dict[str, list[Trace]] = {}
    rows: dict[str, list[dict[str, str]]] = {}
    files: list[Path] = []
    outdir = Path(out) if out is not None else None
    report = [
        title or "# Learned policies and experts on the paper's scenarios",
        "",
        f"{runs} seeded runs per scenario (seed {seed}; the same initial conditions for every "
        f"policy), {n_agents} agents; deterministic actions for learned policies. Mean ± std "
        "over runs; err D_T and err D_I are the mean absolute final errors |D_T − d_p| and "
        "|D_I − d_ij|; collisions in "
        "colliding pair-steps summed over runs.",
    ]
    for s in scenarios:
        traces[s] = [
            simulate(
                p,
                s,
                runs=runs,
                seed=seed,
                n_agents=n_agents,
                name=label,
                num_threads=num_threads,
                progress=progress,
                **config,
            )
            for label, p in policies.items()
        ]
        rows[s] = [summary_row(tr) for tr in traces[s]]
        report += ["", f"## {s} ({PAPER_FIGURES.get(s, '')})", "", markdown_table(rows[s])]
        if outdir is not None and figures:
            fs = plot_scenario(traces[s], outdir)
            files += fs
            report += ["", " ".join(f"![{f.stem}]({f.name})" for f in fs)]
    wall = time.perf_counter() - t0
    report += ["", f"Wall time: {wall:.1f} s."]
    text = "\n".join(report)
    if outdir is not None:
        outdir.mkdir(parents=True, exist_ok=True)
        (outdir / "report.md").write_text(text + "\n")
        files.append(outdir / "report.md")
    return Evaluation(traces, rows, text, files, wall)


#: Fleet sizes of the grid evaluation: the paper's 3, and 6 and 10 (10 above the n = 2 … 8 the
#: general policy is trained on).
GRID_N = (3, 6, 10)


def grid_row(tr: Trace, n_agents: int) -> dict[str, str]:
    """One row of the grid table: the metrics a planner is judged on across fleet sizes."""
    m = run_metrics(tr)
    err = final_errors(tr)
    return {
        "n": str(n_agents),
        "planner": tr.planner,
        "converged": f"{int(m.converged.sum())}/{len(m.converged)}",
        "t_c (s)": _ms(m.t_c, 1),
        "err D_T (m)": f"{err['d_t_err']:.4f}",
        "final E_F (m)": _ms(m.final_e_f, 3),
        "osc. std (m)": _ms(m.oscillation, 3),
        "collisions": f"{int(m.collisions.sum())}",
        "min d_min (m)": f"{np.nanmin(m.min_d_min):.2f}" if np.isfinite(m.min_d_min).any() else "—",
        "dead-band": f"{100 * m.in_dead_band.mean():.0f} %",
    }


@dataclass
class GridEvaluation:
    """Result of :func:`evaluate_grid`: traces[(scenario, n)] in policy order, and the report."""

    traces: dict[tuple[str, int], list[Trace]]
    rows: dict[tuple[str, int], list[dict[str, str]]]
    markdown: str
    files: list[Path] = field(default_factory=list)
    wall_time: float = 0.0


def evaluate_grid(
    policies: Mapping[str, str | Policy],
    scenarios: Sequence[str] = SCENARIOS,
    n_values: Sequence[int] = GRID_N,
    runs: int = 20,
    seed: int = 0,
    out: str | Path | None = None,
    figures: bool = True,
    num_threads: int | None = None,
    progress: Callable[[int], None] | None = None,
    **config: Any,
) -> GridEvaluation:
    """Fly every policy on every (scenario, n) with the default configuration for that n
    (geometry and neighbour slots by SPEC §10); the same `runs` seeded initial conditions
    for every policy. A learned policy must accept every n's observation width
    (:meth:`uav_env.learn.policies.SB3Policy.adapt` pads or cuts neighbour slots).

    Writes ``grid.md`` and, with `figures`, ``grid.png`` (converged runs, t_c and final
    formation error against n, one panel per scenario) to `out`."""
    t0 = time.perf_counter()
    traces: dict[tuple[str, int], list[Trace]] = {}
    rows: dict[tuple[str, int], list[dict[str, str]]] = {}
    report = [
        "# Planners across scenarios and fleet sizes",
        "",
        f"{runs} seeded runs per cell (seed {seed}; the same initial conditions for every "
        "planner), default configuration for each n; deterministic actions for learned "
        "policies. Converged: |D_T − d_p(n)| ≤ 0.1 m and the formation error (D_I for n = 3, "
        "E_F above) ≤ 0.1 m hold to the end; t_c over the converged runs; err D_T = mean "
        "|D_T − d_p| at the end; osc. std = std of D_T after t_c; collisions in colliding "
        "pair-steps summed over runs.",
    ]
    for s in scenarios:
        report += ["", f"## {s}", ""]
        table: list[dict[str, str]] = []
        for n in n_values:
            traces[(s, n)] = [
                simulate(
                    p,
                    s,
                    runs=runs,
                    seed=seed,
                    n_agents=n,
                    name=label,
                    num_threads=num_threads,
                    progress=progress,
                    **config,
                )
                for label, p in policies.items()
            ]
            rows[(s, n)] = [grid_row(tr, n) for tr in traces[(s, n)]]
            table += rows[(s, n)]
        report.append(markdown_table(table))
    files: list[Path] = []
    outdir = Path(out) if out is not None else None
    if outdir is not None:
        outdir.mkdir(parents=True, exist_ok=True)
        if figures:
            files.append(plot_grid(traces, list(policies), scenarios, n_values, outdir))
            report += ["", f"![grid]({files[-1].name})"]
    wall = time.perf_counter() - t0
    report += ["", f"Wall time: {wall:.1f} s."]
    text = "\n".join(report)
    if outdir is not None:
        (outdir / "grid.md").write_text(text + "\n")
        files.append(outdir / "grid.md")
    return GridEvaluation(traces, rows, text, files, wall)


#: Confidence level and resamples of the bootstrap intervals in :func:`evaluate_seeds`.
CONFIDENCE = 0.95
BOOTSTRAP = 4000


def paired_difference(
    a: NDArray[np.float64], b: NDArray[np.float64], rng: np.random.Generator
) -> tuple[float, float, float, int]:
    """Mean of a − b over the runs where both are finite (the same starts flown by two
    planners), with a percentile bootstrap interval at :data:`CONFIDENCE`: (mean, low, high,
    runs). NaNs when no run has both."""
    d = np.asarray(a, float) - np.asarray(b, float)
    d = d[np.isfinite(d)]
    if len(d) == 0:
        return math.nan, math.nan, math.nan, 0
    # Runs are independent starts, so resampling them estimates the spread of the mean.
    means = d[rng.integers(0, len(d), (BOOTSTRAP, len(d)))].mean(axis=1)
    tail = 50 * (1 - CONFIDENCE)
    lo, hi = np.percentile(means, [tail, 100 - tail])
    return float(d.mean()), float(lo), float(hi), len(d)


def _bootstrap_rng(scenario: str, label: str, reference: str) -> np.random.Generator:
    """The resampling stream of one comparison in :func:`evaluate_seeds`, fixed by its names."""
    return np.random.default_rng([zlib.crc32(f"{scenario}/{label}/{reference}".encode())])


def _interval(diff: tuple[float, float, float, int], scale: float, digits: int) -> str:
    mean, lo, hi, k = diff
    if k == 0:
        return "—"
    return f"{scale * mean:+.{digits}f} [{scale * lo:+.{digits}f}, {scale * hi:+.{digits}f}] ({k})"


#: The columns of :func:`evaluate_seeds` that compare a planner with the reference.
_COMPARED = ("seeds converged ≥", "seeds t_c <", "seeds osc. ≤", "Δ t_c (s)", "Δ osc. std (mm)")


def _seed_mean(x: NDArray[np.float64]) -> float:
    return float(np.nanmean(x)) if np.isfinite(x).any() else math.nan


def _pooled(ms: Sequence[RunMetrics], name: str) -> NDArray[np.float64]:
    """One RunMetrics field of every run of every seed, in seed order."""
    return np.concatenate([getattr(m, name) for m in ms])


@dataclass
class SeedsEvaluation:
    """Result of :func:`evaluate_seeds`: metrics[(scenario, label, seed)], the rows per
    scenario (in policy order) and the report."""

    metrics: dict[tuple[str, str, int], RunMetrics]
    rows: dict[str, list[dict[str, str]]]
    markdown: str
    files: list[Path] = field(default_factory=list)
    wall_time: float = 0.0


def evaluate_seeds(
    policies: Mapping[str, str | Policy],
    scenarios: Sequence[str] = SCENARIOS,
    seeds: Sequence[int] = tuple(range(10)),
    runs: int = 20,
    n_agents: int = 3,
    reference: str = "pso",
    out: str | Path | None = None,
    num_threads: int | None = None,
    progress: Callable[[int], None] | None = None,
    **config: Any,
) -> SeedsEvaluation:
    """Repeat the evaluation of :func:`evaluate` on several seeds and compare every planner
    with `reference` on the same starts.

    One seed's 20 runs decide a comparison of means only when the planners are far apart:
    where both fly at the limit the action box sets, which of two means is lower changes
    from seed to seed. So for each planner and scenario the table gives, besides the pooled
    figures, on how many seeds its mean is no worse than the reference's, and the paired
    difference over every run both converged in, with a bootstrap interval
    (:func:`paired_difference`; runs as the resampled unit, a fixed seed for the resampling).

    Writes ``seeds.md`` to `out`. `reference` must be one of the labels of `policies`."""
    from uav_env.errors import ConfigError

    if reference not in policies:
        raise ConfigError(
            f"reference {reference!r} is not one of the planners evaluated: {list(policies)}"
        )
    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise ConfigError(f"seeds must be distinct non-negative integers, got {seeds}")
    if runs < 1:
        raise ConfigError(f"runs must be at least 1, got {runs}")
    t0 = time.perf_counter()
    metrics: dict[tuple[str, str, int], RunMetrics] = {}
    rows: dict[str, list[dict[str, str]]] = {}
    labels = list(policies)
    report = [
        "# Planners over several seeds",
        "",
        f"Seeds {', '.join(map(str, seeds))}: {runs} runs each, the same starts for every "
        f"planner; {n_agents} agents; deterministic actions for learned policies. "
        "Converged: runs over every seed. t_c and osc. std (of D_T after t_c): the mean of "
        "the seeds' means ± their std. Seeds ≥ / < / ≤: on how many seeds the planner's "
        f"mean beats or ties {reference}'s (converged runs ≥, t_c <, osc. ≤). Δ: the paired "
        f"difference to {reference} over the runs both converged in (their number in "
        f"brackets), mean [{100 * CONFIDENCE:.0f} % bootstrap interval].",
    ]
    for s in scenarios:
        for seed in seeds:
            for label, p in policies.items():
                tr = simulate(
                    p,
                    s,
                    runs=runs,
                    seed=seed,
                    n_agents=n_agents,
                    name=label,
                    num_threads=num_threads,
                    progress=progress,
                    **config,
                )
                metrics[(s, label, seed)] = run_metrics(tr)
        ref = [metrics[(s, reference, seed)] for seed in seeds]
        rows[s] = []
        for label in labels:
            ms = [metrics[(s, label, seed)] for seed in seeds]
            tc = np.array([_seed_mean(m.t_c) for m in ms])
            osc = np.array([_seed_mean(m.oscillation) for m in ms])
            row = {
                "planner": label,
                "converged": f"{sum(int(m.converged.sum()) for m in ms)}/{runs * len(seeds)}",
                "t_c (s)": _ms(tc),
                "osc. std (mm)": _ms(1e3 * osc, 1),
                "collisions": f"{int(sum(m.collisions.sum() for m in ms))}",
            }
            if label == reference:
                row |= dict.fromkeys(_COMPARED, "—")
            else:
                rtc = np.array([_seed_mean(m.t_c) for m in ref])
                rosc = np.array([_seed_mean(m.oscillation) for m in ref])
                k = len(seeds)
                n_conv = [int(m.converged.sum()) for m in ms]
                conv = sum(c >= int(r.converged.sum()) for c, r in zip(n_conv, ref, strict=True))
                # Each comparison draws its resamples from its own stream, so its interval
                # does not depend on which other planners and scenarios share the run.
                rng = _bootstrap_rng(s, label, reference)
                d_tc = paired_difference(_pooled(ms, "t_c"), _pooled(ref, "t_c"), rng)
                d_osc = paired_difference(
                    _pooled(ms, "oscillation"), _pooled(ref, "oscillation"), rng
                )
                row |= {
                    "seeds converged ≥": f"{conv}/{k}",
                    "seeds t_c <": f"{int((tc < rtc).sum())}/{k}",
                    "seeds osc. ≤": f"{int((osc <= rosc).sum())}/{k}",
                    "Δ t_c (s)": _interval(d_tc, 1.0, 2),
                    "Δ osc. std (mm)": _interval(d_osc, 1e3, 1),
                }
            rows[s].append(row)
        report += ["", f"## {s}", "", markdown_table(rows[s])]
    files: list[Path] = []
    wall = time.perf_counter() - t0
    report += ["", f"Wall time: {wall:.1f} s."]
    text = "\n".join(report)
    if out is not None:
        outdir = Path(out)
        outdir.mkdir(parents=True, exist_ok=True)
        (outdir / "seeds.md").write_text(text + "\n")
        files.append(outdir / "seeds.md")
    return SeedsEvaluation(metrics, rows, text, files, wall)


#: The factors :func:`calibrate_gain` tries unless told otherwise.
CALIBRATION_FACTORS = (1.0, 1.25, 1.5, 1.6, 1.7, 1.75, 1.8, 1.9, 2.0, 2.25, 2.5)
#: Its starts: 200 runs of seed 10, judged in ten blocks of 20. No seed that `uav-env paper`
#: and the docs' ten-seed tables report (0–9) is among them, and one batch of 200 fleets costs
#: about what two batches of 20 do (the policy's forward pass dominates).
CALIBRATION_SEED = 10
CALIBRATION_RUNS = 200
CALIBRATION_BLOCK = 20


@dataclass
class Calibration:
    """Result of :func:`calibrate_gain`: the factor chosen and one row per factor tried."""

    vector: str
    factor: float
    rows: list[dict[str, Any]]
    wall_time: float


def calibrate_gain(
    policy: Policy,
    vector: str = "velocity",
    factors: Sequence[float] = CALIBRATION_FACTORS,
    scenario: str = "switching_target",
    seed: int = CALIBRATION_SEED,
    runs: int = CALIBRATION_RUNS,
    block: int = CALIBRATION_BLOCK,
    reference: str = "pso",
    num_threads: int | None = None,
) -> Calibration:
    """Choose the deployment gain of one error vector of an error-basis policy
    (``ErrorBasisPolicy.set_gains``) against `reference` on held-out starts.

    Each factor in `factors` multiplies the policy's learned coefficient of `vector` (its
    other gains are kept); the policy flies `runs` runs of `scenario` from `seed`, and the
    reference the same starts. The runs are cut into blocks of `block` (each like one seed of
    `uav-env paper`), and the factor chosen is the one with the most blocks where the policy's
    mean t_c is below the reference's *and* its mean oscillation no worse; a tie goes to the
    lower paired mean t_c. Why a probe and not training: the velocity damping decides on the
    switching target whether the drones overrun the ring, which flips most legs between
    converging on the radius and on the formation within a factor of 0.1–0.2, and where that
    threshold lies differs between two trainings of the same recipe (docs/TRAINING.md, "The
    deployed damping").

    The policy is left with its gains as they were; set the chosen one with
    ``policy.policy.set_gains({..., vector: result.factor})``."""
    from uav_env.errors import ConfigError

    net = getattr(policy, "policy", None)
    if net is None or not hasattr(net, "set_gains"):
        raise ConfigError(
            "calibrate_gain needs a policy whose network has gains (an SB3Policy over "
            f"uav_env.learn.features.ErrorBasisPolicy), got {type(policy).__name__}"
        )
    if vector not in net.basis:
        raise ConfigError(f"{vector!r} is not a vector of this policy's basis {list(net.basis)}")
    factors = [float(f) for f in factors]
    if not factors or not all(math.isfinite(f) and f >= 0.0 for f in factors):
        raise ConfigError(f"factors must be finite numbers ≥ 0, at least one; got {factors}")
    if seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {seed}")
    if block < 1 or runs < block or runs % block:
        raise ConfigError(
            f"runs must be a positive multiple of block (≥ 1), got runs={runs}, block={block}"
        )
    t0 = time.perf_counter()

    def blocks(m: RunMetrics, name: str) -> NDArray[np.float64]:
        x = getattr(m, name).reshape(-1, block)
        return np.array([_seed_mean(b) for b in x])

    ref = run_metrics(simulate(reference, scenario, runs, seed, num_threads=num_threads))
    ref_tc, ref_osc = blocks(ref, "t_c"), blocks(ref, "oscillation")
    kept = dict(net.gains)
    rng = np.random.default_rng(0)
    rows: list[dict[str, Any]] = []
    best: tuple[tuple[int, float], float] | None = None
    try:
        for f in factors:
            net.set_gains({**kept, vector: f})
            m = run_metrics(simulate(policy, scenario, runs, seed, num_threads=num_threads))
            faster = blocks(m, "t_c") < ref_tc
            smoother = blocks(m, "oscillation") <= ref_osc
            d_tc = paired_difference(m.t_c, ref.t_c, rng)
            d_osc = paired_difference(m.oscillation, ref.oscillation, rng)
            both = int((faster & smoother).sum())
            rows.append(
                {
                    "factor": f,
                    "blocks_both_better": both,
                    "blocks_t_c_better": int(faster.sum()),
                    "blocks_osc_no_worse": int(smoother.sum()),
                    "delta_t_c": list(d_tc[:3]),
                    "delta_osc": list(d_osc[:3]),
                }
            )
            # NaN (no run converged under both) ranks last among equal counts.
            key = (both, -d_tc[0] if math.isfinite(d_tc[0]) else -math.inf)
            if best is None or key > best[0]:
                best = (key, f)
    finally:
        net.set_gains(kept)
    assert best is not None
    return Calibration(vector, best[1], rows, time.perf_counter() - t0)


def plot_grid(
    traces: Mapping[tuple[str, int], Sequence[Trace]],
    labels: Sequence[str],
    scenarios: Sequence[str],
    n_values: Sequence[int],
    out: Path,
) -> Path:
    """Converged runs, mean t_c and mean final E_F against n: one column per scenario."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = ("converged runs", "t_c (s)", "final err D_T (m)")
    fig, axes = plt.subplots(
        len(metrics), len(scenarios), figsize=(3.2 * len(scenarios), 7.5), squeeze=False
    )
    for c, s in enumerate(scenarios):
        for k, label in enumerate(labels):
            vals: list[list[float]] = [[], [], []]
            for n in n_values:
                tr = traces[(s, n)][k]
                m = run_metrics(tr)
                vals[0].append(float(m.converged.sum()))
                vals[1].append(float(np.nanmean(m.t_c)) if m.converged.any() else math.nan)
                vals[2].append(final_errors(tr)["d_t_err"])
            for r in range(len(metrics)):
                axes[r][c].plot(n_values, vals[r], "o-", label=label, color=f"C{k % 10}")
        axes[0][c].set_title(s)
        for r, name in enumerate(metrics):
            axes[r][c].set_xticks(list(n_values))
            axes[r][c].grid(alpha=0.3)
            if c == 0:
                axes[r][c].set_ylabel(name)
        axes[-1][c].set_xlabel("n (agents)")
        axes[-1][c].set_yscale("log")
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    f = out / "grid.png"
    fig.savefig(f, dpi=100)
    plt.close(fig)
    return f


def comparison_callback(
    scenario: str,
    n_agents: int,
    vec_normalize: Any,
    eval_freq: int,
    runs: int = 8,
    seed: int = 10_000,
    save_dir: str | Path | None = None,
    expert: str = "pso",
    verbose: int = 1,
    at_start: bool = False,
    **config: Any,
) -> Any:
    """An SB3 callback that evaluates the model against an expert every `eval_freq` steps.

    Each evaluation flies `runs` seeded runs (seed `seed`, held out from the usual seed-0
    test runs) with the current deterministic policy and the current VecNormalize statistics,
    logs ``eval/d_t_err``, ``eval/d_i_err``, ``eval/collisions``, ``eval/converged`` and the
    ratios to the expert's errors (``eval/d_t_ratio``, ``eval/d_i_ratio``) to the logger
    (tensorboard), and with `save_dir` saves ``best_model.zip`` and
    ``best_vecnormalize.pkl`` whenever the score max(ratio_T, ratio_I) (+1 per collision)
    improves. With `at_start`, the model is also evaluated when training starts (so a
    fine-tuned model's "best" can be its starting point). The callback's ``history`` holds
    every evaluation.
    """
    from stable_baselines3.common.callbacks import BaseCallback

    from uav_env.learn.policies import SB3Policy

    ref = final_errors(simulate(expert, scenario, runs, seed, n_agents, **config))

    class ExpertComparison(BaseCallback):
        def __init__(self) -> None:
            super().__init__(verbose)
            self.reference = ref
            self.history: list[dict[str, float]] = []
            self.best = math.inf
            self.eval_time = 0.0
            self._last = 0

        def _on_training_start(self) -> None:
            if at_start and not self.history:
                self._last = self.num_timesteps
                self.run()

        def _on_step(self) -> bool:
            if self.num_timesteps - self._last >= eval_freq:
                self._last = self.num_timesteps
                self.run()
            return True

        def run(self) -> dict[str, float]:
            t0 = time.perf_counter()
            pol = SB3Policy.from_vec_normalize(self.model, vec_normalize)
            err = final_errors(simulate(pol, scenario, runs, seed, n_agents, **config))
            rt = err["d_t_err"] / max(ref["d_t_err"], 1e-9)
            ri = err["d_i_err"] / max(ref["d_i_err"], 1e-9)
            extra = max(0.0, err["collisions"] - ref["collisions"])
            score = max(rt, ri) + extra
            rec = {
                "timesteps": float(self.num_timesteps),
                **err,
                "d_t_ratio": rt,
                "d_i_ratio": ri,
                "score": score,
            }
            self.history.append(rec)
            for k in ("d_t_err", "d_i_err", "collisions", "converged", "d_t_ratio", "d_i_ratio"):
                self.logger.record(f"eval/{k}", err.get(k, rec.get(k)))
            if save_dir is not None and score < self.best:
                d = Path(save_dir)
                d.mkdir(parents=True, exist_ok=True)
                self.model.save(d / "best_model.zip")
                if vec_normalize is not None:
                    vec_normalize.save(str(d / "best_vecnormalize.pkl"))
            self.best = min(self.best, score)
            self.eval_time += time.perf_counter() - t0
            if self.verbose:
                print(
                    f"[eval @ {self.num_timesteps}] |D_T-d_p| {err['d_t_err']:.4f} "
                    f"({rt:.2f}x {expert}), |D_I-d_ij| {err['d_i_err']:.4f} ({ri:.2f}x), "
                    f"collisions {err['collisions']:.0f} ({expert}: {ref['collisions']:.0f}), "
                    f"converged {err['converged']:.0%}",
                    flush=True,
                )
            return rec

    return ExpertComparison()


# --- command line (``uav-env eval`` and examples/evaluate.py) -------------------------------


def available_experts(names: Sequence[str], scenario: str = "fixed_target") -> list[str]:
    """The experts among `names` this build can run (e.g. drops one not implemented yet)."""
    from uav_env.batch import FleetBatch
    from uav_env.errors import UavEnvError

    ok = []
    for name in names:
        try:
            FleetBatch(1, scenario, 3, 0, num_threads=1).expert_actions(name)
        except UavEnvError as e:
            print(f"uav-env eval: skipping expert {name!r}: {e}", file=sys.stderr)
            continue
        ok.append(name)
    return ok


def add_run_arguments(p: argparse.ArgumentParser, seed_group: Any = None) -> None:
    """The options ``uav-env paper`` and ``eval`` share: ``--scenarios``, ``--runs``,
    ``--seed`` (into `seed_group` when given) and ``--n-agents``."""
    from uav_env.eval._checks import non_negative_int, positive_int

    p.add_argument(
        "--scenarios",
        nargs="+",
        choices=SCENARIOS,
        default=list(SCENARIOS),
        help="the scenarios to fly",
    )
    p.add_argument(
        "--runs",
        type=positive_int,
        default=20,
        help="seeded runs per scenario; every planner flies the same starts",
    )
    (seed_group or p).add_argument(
        "--seed", type=non_negative_int, default=0, help="seed of the runs' starts and streams"
    )
    p.add_argument("--n-agents", type=positive_int, default=3, help="drones per fleet")


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``uav-env eval``."""
    from uav_env.batch import EXPERTS
    from uav_env.eval._checks import non_negative_int, positive_int

    p.add_argument(
        "--model",
        action="append",
        default=[],
        metavar="LABEL=PATH[:STATS]",
        help="a saved SB3 model (repeatable); STATS: its VecNormalize file",
    )
    p.add_argument(
        "--shipped",
        action="store_true",
        help="include the pretrained PPO policy shipped in uav_env/data (the general one)",
    )
    p.add_argument(
        "--experts",
        nargs="*",
        choices=EXPERTS,
        default=list(EXPERTS),
        help="default: all; none (an empty list) to evaluate only --shipped and --model",
    )
    seed = p.add_mutually_exclusive_group()
    add_run_arguments(p, seed)
    seed.add_argument(
        "--seeds",
        type=non_negative_int,
        nargs="+",
        default=None,
        metavar="S",
        help="repeat on these seeds and compare every planner with --reference on the same "
        "starts (paired differences, bootstrap intervals); writes seeds.md",
    )
    p.add_argument(
        "--reference",
        default="pso",
        help="the planner --seeds compares the others with (a label: pso, ppo, a --model's)",
    )
    p.add_argument(
        "--grid",
        type=positive_int,
        nargs="*",
        default=None,
        metavar="N",
        help="evaluate over fleet sizes instead of --n-agents (no N: 3 6 10); writes grid.md "
        "and grid.png",
    )
    p.add_argument("--out", default="eval_results", help="directory of the tables and figures")
    p.add_argument("--no-figures", action="store_true", help="tables only")
    p.add_argument(
        "--torch-threads",
        type=positive_int,
        default=1,
        help="torch threads for the policies (1 is fastest for these small networks)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _is_rllib_checkpoint(path: str) -> bool:
    """A directory RLlib wrote (needs the ``[rllib]`` extra to load)."""
    if not Path(path).is_dir():
        return False
    from uav_env.envs import rllib

    return rllib.is_checkpoint(path)


def policies_from_args(args: argparse.Namespace) -> dict[str, str | Policy]:
    """label → policy for the experts, the shipped policy and the ``--model`` entries."""
    pols: dict[str, str | Policy] = {
        e: e for e in available_experts(args.experts, args.scenarios[0])
    }
    if args.shipped or args.model:
        import torch

        from uav_env.learn.policies import load_policy, load_shipped_policy

        torch.set_num_threads(args.torch_threads)
        if args.shipped:
            pols["ppo"] = load_shipped_policy()
        for spec in args.model:
            label, sep, rest = spec.partition("=")
            if not sep:
                label, rest = Path(spec).stem, spec
            path, _, stats = rest.partition(":")
            if _is_rllib_checkpoint(path):
                from uav_env.envs import rllib

                pols[label] = rllib.load_policy(path, name=label)
            else:
                pols[label] = load_policy(path, stats or None, name=label)
    return pols


def run_cli(args: argparse.Namespace) -> int:
    """``uav-env eval``: evaluate, print the report, write it with the figures."""
    from tqdm import tqdm

    from uav_env.batch import EXPERTS, FleetBatch
    from uav_env.errors import ConfigError
    from uav_env.eval._checks import check_out_dir

    if args.seeds is not None and args.grid is not None:
        raise ConfigError("--seeds and --grid cannot be combined: give one of them")
    if not (args.experts or args.shipped or args.model):
        raise ConfigError(
            "nothing to evaluate: --experts is empty and there is no --shipped or --model; "
            f"expected at least one planner (experts: {' '.join(EXPERTS)})"
        )
    check_out_dir(args.out, "--out")  # made by the evaluation when it writes its report
    try:
        pols = policies_from_args(args)
    except ImportError as e:  # --shipped or --model without the sb3 extra
        raise ConfigError(f"{'--shipped' if args.shipped else '--model'}: {e}") from None
    if not pols:
        raise ConfigError(
            f"nothing to evaluate: none of --experts {' '.join(args.experts)} runs in this build"
        )
    if args.seeds is not None:
        steps = sum(
            FleetBatch(1, s, args.n_agents, 0, num_threads=1).max_steps for s in args.scenarios
        )
        total = steps * len(pols) * len(args.seeds)
        with tqdm(total=total, unit="step", desc="seeds", disable=args.quiet) as bar:
            sev = evaluate_seeds(
                pols,
                args.scenarios,
                args.seeds,
                args.runs,
                args.n_agents,
                args.reference,
                args.out,
                progress=bar.update,
            )
        print(sev.markdown)
        print(f"\nwrote {Path(args.out) / 'seeds.md'}")
        return 0
    if args.grid is not None:
        n_values = args.grid or list(GRID_N)
        steps = sum(
            FleetBatch(1, s, n, 0, num_threads=1).max_steps
            for s in args.scenarios
            for n in n_values
        )
        with tqdm(total=steps * len(pols), unit="step", desc="grid", disable=args.quiet) as bar:
            grid = evaluate_grid(
                pols,
                args.scenarios,
                n_values,
                args.runs,
                args.seed,
                args.out,
                figures=not args.no_figures,
                progress=bar.update,
            )
        print(grid.markdown)
        print(f"\nwrote {Path(args.out) / 'grid.md'}")
        return 0
    steps = sum(FleetBatch(1, s, args.n_agents, 0, num_threads=1).max_steps for s in args.scenarios)
    with tqdm(total=steps * len(pols), unit="step", desc="eval", disable=args.quiet) as bar:
        ev = evaluate(
            pols,
            args.scenarios,
            args.runs,
            args.seed,
            args.n_agents,
            args.out,
            figures=not args.no_figures,
            progress=bar.update,
        )
    print(ev.markdown)
    print(
        f"\nwrote {Path(args.out) / 'report.md'}" + ("" if args.no_figures else " and the figures")
    )
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of examples/evaluate.py (the same options as ``uav-env eval``)."""
    from uav_env.eval._checks import DefaultsFormatter

    p = argparse.ArgumentParser(
        prog="evaluate",
        description="evaluate policies and experts",
        formatter_class=DefaultsFormatter,
    )
    add_arguments(p)
    return run_cli(p.parse_args(argv))
