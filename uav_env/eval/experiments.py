"""The paper's experiments (§3.2, §4.2–4.5): run planners on the scenarios over many seeded
runs at once (one FleetBatch, one fleet per run), compute the metrics of SPEC §7, print tables
and draw the figures analogous to the paper's.

Every planner sees the same initial conditions: run k of a scenario is fleet k of a batch built
with the same seed, whatever the planner.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from uav_env.batch import FleetBatch

__all__ = [
    "PAPER_FIGURES",
    "LegMetrics",
    "RunMetrics",
    "Trace",
    "leg_metrics",
    "markdown_table",
    "plot_scenario",
    "run_metrics",
    "simulate",
    "summarise",
]

#: A policy maps observations (E, n, O) to actions (E, n, A).
Policy = Callable[[NDArray[np.float32]], NDArray[np.float32]]

#: Which of the paper's figures each scenario's plots correspond to.
PAPER_FIGURES: dict[str, str] = {
    "fixed_target": "Figs 2–5",
    "switching_target": "Figs 7–9",
    "disturbance": "Figs 10–11",
    "moving_target": "Figs 12–14",
    "member_failure": "Figs 15–16",
}

#: Band around the desired distances that counts as converged, m (SPEC §7).
TOLERANCE = 0.1


@dataclass
class Trace:
    """Time series of one planner on one scenario, over E runs (fleets)."""

    planner: str
    scenario: str
    time: NDArray[np.float64]  # (T+1,)
    d_t: NDArray[np.float64]  # (T+1, E)
    d_i: NDArray[np.float64]  # (T+1, E)
    d_min: NDArray[np.float64]  # (T+1, E)
    collisions: NDArray[np.float64]  # (T+1, E)
    e_f: NDArray[np.float64]  # (T+1, E): formation error E_F (SPEC §10)
    dead_band: NDArray[np.bool_]  # (T+1, E, n): Λ_i(0) inside the agent's dead-band
    desired_d_i: NDArray[np.float64]  # (T+1, E): mean desired distance of the live pairs
    position: NDArray[np.float64]  # (T+1, E, n, 3)
    target: NDArray[np.float64]  # (T+1, E, 3)
    alive: NDArray[np.bool_]  # (T+1, E, n)
    cost: NDArray[np.float64]  # (T+1, E, n)
    effort: NDArray[np.float64]  # (T, E): mean ‖action‖ of the live agents
    target_distance: float
    lambda_min: float
    legs: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))  # (T+1,)


def _desired_mean(pairs: NDArray[np.float64], alive: NDArray[np.bool_]) -> NDArray[np.float64]:
    """Mean desired distance over the live pairs of each fleet: (E, n) → (E,)."""
    n = pairs.shape[0]
    iu = np.triu_indices(n, 1)
    if len(iu[0]) == 0:
        return np.full(alive.shape[0], np.nan)
    live = alive[:, iu[0]] & alive[:, iu[1]]
    d = pairs[iu]
    with np.errstate(invalid="ignore", divide="ignore"):
        return (live * d).sum(1) / live.sum(1)


def simulate(
    planner: str | Policy,
    scenario: str = "fixed_target",
    runs: int = 20,
    seed: int = 0,
    n_agents: int = 3,
    name: str | None = None,
    num_threads: int | None = None,
    progress: Callable[[int], None] | None = None,
    **config: Any,
) -> Trace:
    """Fly `runs` fleets of `scenario` for one episode under `planner` (an expert name or a
    policy on (E, n, O) observations) and record the metrics."""
    b = FleetBatch(runs, scenario, n_agents, seed, num_threads, autoreset="disabled", **config)
    steps = b.max_steps
    pairs = b.pair_distances
    cfg = b.config
    target_legs = cfg["target"]["kind"] == "switching"
    interval = cfg["target"].get("interval", math.inf)

    def record() -> tuple:
        m = b.metrics
        return (
            m[:, 0].copy(),
            m[:, 1].copy(),
            m[:, 2].copy(),
            m[:, 3].copy(),
            _desired_mean(pairs, b.alive),
            b.position.copy(),
            b.target_position.copy(),
            b.alive.copy(),
            b.cost.copy(),
            m[:, 4].copy(),
            b.dead_band.copy(),
        )

    rows = [record()]
    effort = []
    times = [0.0]
    for _ in range(steps):
        a = b.expert_actions(planner) if isinstance(planner, str) else planner(b.obs.copy())
        a = np.asarray(a, np.float32)
        live = b.alive
        norms = np.linalg.norm(a, axis=-1)
        with np.errstate(invalid="ignore"):
            effort.append((norms * live).sum(1) / np.maximum(live.sum(1), 1))
        b.step(a)
        rows.append(record())
        times.append(float(b.time[0]))
        if progress is not None:
            progress(1)
    cols = list(zip(*rows, strict=True))
    t = np.asarray(times)
    legs = np.floor(t / interval + 1e-9).astype(np.int64) if target_legs else np.zeros_like(t, int)
    # A leg that starts on the episode's last second (the switch due at the very end) has no
    # time to form: drop it, so "final" means the end of the last full leg.
    if target_legs:
        keep = legs <= legs[t <= t[-1] - 1.0].max()
        rows = [r for r, k in zip(rows, keep, strict=True) if k]
        cols = list(zip(*rows, strict=True))
        effort = [x for x, k in zip(effort, keep[1:], strict=True) if k]
        t, legs = t[keep], legs[keep]
    return Trace(
        planner=name or (planner if isinstance(planner, str) else "policy"),
        scenario=scenario,
        time=t,
        d_t=np.stack(cols[0]),
        d_i=np.stack(cols[1]),
        d_min=np.stack(cols[2]),
        collisions=np.stack(cols[3]),
        desired_d_i=np.stack(cols[4]),
        position=np.stack(cols[5]),
        target=np.stack(cols[6]),
        alive=np.stack(cols[7]),
        cost=np.stack(cols[8]),
        e_f=np.stack(cols[9]),
        dead_band=np.stack(cols[10]),
        effort=np.stack(effort),
        target_distance=float(cfg["geometry"]["target_distance"]),
        lambda_min=float(cfg["cost"]["lambda_min"]),
        legs=legs,
    )


@dataclass
class RunMetrics:
    """SPEC §7 metrics of every run of a trace (arrays of length E)."""

    t_c: NDArray[np.float64]  # convergence time (mean over legs), s; NaN if not converged
    converged: NDArray[np.bool_]
    final_d_t: NDArray[np.float64]
    final_d_i: NDArray[np.float64]
    final_e_f: NDArray[np.float64]
    min_d_min: NDArray[np.float64]
    collisions: NDArray[np.float64]  # colliding pair-steps
    overshoot: NDArray[np.float64]  # how far D_T passes d_p after first reaching it, m
    oscillation: NDArray[np.float64]  # std of D_T after t_c, m
    tracking: NDArray[np.float64]  # mean |D_T − d_p| over the second half, m
    path_length: NDArray[np.float64]  # mean per live agent, m
    effort: NDArray[np.float64]  # mean ‖action‖
    in_dead_band: NDArray[np.float64]  # fraction of live agents inside the dead-band at the end


def _convergence(t: NDArray, ok: NDArray) -> float:
    """First time after which `ok` holds to the end (NaN if the last sample fails)."""
    if not ok[-1]:
        return math.nan
    bad = np.flatnonzero(~ok)
    return float(t[0] if len(bad) == 0 else t[bad[-1] + 1])


def _overshoot(d_t: NDArray[np.float64], dp: float) -> float:
    """How far D_T passes d_p after first reaching it (SPEC §7), on the far side from where it
    started: below d_p for a fleet that starts outside the ring (the usual approach), above
    it for one that starts inside; 0 if it never reaches d_p or does not pass it."""
    if not d_t[0] < dp:
        reached = np.flatnonzero(d_t <= dp)
        return max(0.0, dp - float(np.nanmin(d_t[reached[0] :]))) if len(reached) else 0.0
    reached = np.flatnonzero(d_t >= dp)
    return max(0.0, float(np.nanmax(d_t[reached[0] :])) - dp) if len(reached) else 0.0


def _in_band(tr: Trace) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """(T+1, E) masks of the two convergence conditions (SPEC §7): the radius, D_T within
    the band of d_p, and the formation (D_I for three agents, E_F beyond)."""
    ok_t = np.abs(tr.d_t - tr.target_distance) <= TOLERANCE
    with np.errstate(invalid="ignore"):
        if tr.alive.shape[-1] > 3:
            # SPEC §10: beyond three agents the mean pairwise distance says little; the ring
            # neighbours' formation error E_F decides.
            ok_i = np.isnan(tr.e_f) | (tr.e_f <= TOLERANCE)
        else:
            ok_i = np.isnan(tr.d_i) | (np.abs(tr.d_i - tr.desired_d_i) <= TOLERANCE)
    return ok_t, ok_i


def _legs(
    tr: Trace, ok: NDArray[np.bool_], k: int
) -> Iterator[tuple[NDArray[np.intp], float, int]]:
    """Each leg of run k, in order: its sample indices, its convergence time under `ok`
    (NaN if it does not converge) and the index in the leg of its first settled sample."""
    for leg in np.unique(tr.legs):
        sel = np.flatnonzero(tr.legs == leg)
        c = _convergence(tr.time[sel], ok[sel, k])
        yield sel, c, len(sel) if math.isnan(c) else int(np.searchsorted(tr.time[sel], c))


def run_metrics(tr: Trace) -> RunMetrics:
    """Compute the SPEC §7 metrics of each run."""
    e = tr.d_t.shape[1]
    dp = tr.target_distance
    ok_t, ok_i = _in_band(tr)
    ok = ok_t & ok_i
    t_c = np.full(e, math.nan)
    osc = np.full(e, math.nan)
    over = np.zeros(e)
    for k in range(e):
        per_leg, settled = [], []
        for sel, c, first in _legs(tr, ok, k):
            per_leg.append(c - tr.time[sel[0]])
            if not math.isnan(c):
                settled.append(tr.d_t[sel[first:], k])
            # Per leg, the largest over them: each switch of the target is a new approach.
            over[k] = max(over[k], _overshoot(tr.d_t[sel, k], dp))
        t_c[k] = float(np.mean(per_leg))
        if settled and not math.isnan(t_c[k]):
            osc[k] = float(np.nanstd(np.concatenate(settled)))
    steps = np.linalg.norm(np.diff(tr.position, axis=0), axis=-1)  # (T, E, n)
    live = tr.alive[:-1] | tr.alive[1:]
    path = (steps * live).sum(0).sum(-1) / np.maximum(tr.alive[0].sum(-1), 1)
    half = len(tr.time) // 2
    alive_end = tr.alive[-1]
    band = tr.dead_band[-1] & alive_end
    return RunMetrics(
        t_c=t_c,
        converged=~np.isnan(t_c),
        final_d_t=tr.d_t[-1],
        final_d_i=tr.d_i[-1],
        final_e_f=tr.e_f[-1],
        min_d_min=np.nanmin(tr.d_min, axis=0) if tr.alive.shape[-1] > 1 else np.full(e, np.nan),
        collisions=tr.collisions.sum(0),
        overshoot=over,
        oscillation=osc,
        tracking=np.nanmean(np.abs(tr.d_t[half:] - dp), axis=0),
        path_length=path,
        effort=tr.effort.mean(0),
        in_dead_band=band.sum(-1) / np.maximum(alive_end.sum(-1), 1),
    )


@dataclass
class LegMetrics:
    """Convergence of every leg of every run (arrays (E, L); one leg but for the switching
    target): what the oscillation of :class:`RunMetrics` is made of.

    A run's oscillation is the std of D_T over the samples from t_c to the end of each
    converged leg, put together, so it is fixed by each leg's samples, mean and std here.
    A leg whose radius entered the band last starts its settled part with D_T near the edge
    of the band and the fleet's last drone still arriving; one whose formation entered last
    starts it with the radius already settled. Which of the two a planner's legs are decides
    most of its oscillation (docs/TRAINING.md, "Why the oscillation bar is met on seed 0
    only")."""

    t_c: NDArray[np.float64]  # from the leg's start, s; NaN if the leg did not converge
    samples: NDArray[np.int64]  # D_T samples from t_c to the leg's end (0: not converged)
    mean: NDArray[np.float64]  # mean of D_T − d_p over them, m
    std: NDArray[np.float64]  # their std, m
    d_t_at_t_c: NDArray[np.float64]  # D_T − d_p at t_c, m
    radius_last: NDArray[np.bool_]  # D_T was out of the band on the sample before t_c
    formation_last: NDArray[np.bool_]  # D_I (n = 3) or E_F was out of it then


def leg_metrics(tr: Trace) -> LegMetrics:
    """Per-leg convergence of each run of a trace (see :class:`LegMetrics`)."""
    e = tr.d_t.shape[1]
    ok_t, ok_i = _in_band(tr)
    ok = ok_t & ok_i
    shape = (e, len(np.unique(tr.legs)))
    out = LegMetrics(
        t_c=np.full(shape, math.nan),
        samples=np.zeros(shape, np.int64),
        mean=np.full(shape, math.nan),
        std=np.full(shape, math.nan),
        d_t_at_t_c=np.full(shape, math.nan),
        radius_last=np.zeros(shape, bool),
        formation_last=np.zeros(shape, bool),
    )
    for k in range(e):
        for m, (sel, c, first) in enumerate(_legs(tr, ok, k)):
            if math.isnan(c):
                continue
            settled = tr.d_t[sel[first:], k] - tr.target_distance
            out.t_c[k, m] = c - tr.time[sel[0]]
            out.samples[k, m] = len(settled)
            out.mean[k, m] = float(np.mean(settled))
            out.std[k, m] = float(np.std(settled))
            out.d_t_at_t_c[k, m] = float(settled[0])
            if first > 0:
                out.radius_last[k, m] = not ok_t[sel[first - 1], k]
                out.formation_last[k, m] = not ok_i[sel[first - 1], k]
    return out


def _ms(x: NDArray[np.float64], digits: int = 2) -> str:
    x = np.asarray(x, float)
    x = x[~np.isnan(x)]
    if len(x) == 0:
        return "—"
    return f"{x.mean():.{digits}f} ± {x.std():.{digits}f}"


def summarise(tr: Trace) -> dict[str, str]:
    """One table row: mean ± std over the runs (min for d_min, totals for collisions)."""
    m = run_metrics(tr)
    return {
        "planner": tr.planner,
        "converged": f"{int(m.converged.sum())}/{len(m.converged)}",
        "t_c (s)": _ms(m.t_c, 1),
        "final D_T (m)": _ms(m.final_d_t, 3),
        "final D_I (m)": _ms(m.final_d_i, 3),
        "min d_min (m)": f"{np.nanmin(m.min_d_min):.2f}" if np.isfinite(m.min_d_min).any() else "—",
        "collisions": f"{int(m.collisions.sum())}",
        "overshoot (m)": _ms(m.overshoot, 2),
        "osc. std (m)": _ms(m.oscillation, 3),
        "tracking (m)": _ms(m.tracking, 3),
        "path (m)": _ms(m.path_length, 1),
        "dead-band": f"{100 * m.in_dead_band.mean():.0f} %",
    }


def markdown_table(rows: Sequence[dict[str, str]]) -> str:
    """Rows of equal keys as a markdown table."""
    if not rows:
        return ""
    keys = list(rows[0])
    out = ["| " + " | ".join(keys) + " |", "|" + "|".join("---" for _ in keys) + "|"]
    out += ["| " + " | ".join(r[k] for k in keys) + " |" for r in rows]
    return "\n".join(out)


_COLOURS = {"pso": "tab:blue", "apf": "tab:orange", "mpc": "tab:green", "ppo": "tab:red"}


def plot_scenario(traces: Sequence[Trace], out: Path, run: int = 0) -> list[Path]:
    """Write the scenario's figures: trajectories of run `run` per planner, and the mean
    inter-agent distance and mean distance to target over time (mean and min–max band over
    runs, desired values dashed). Returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    scen = traces[0].scenario
    files = []
    fig, axes = plt.subplots(1, len(traces), figsize=(4.2 * len(traces), 4.2), squeeze=False)
    for ax, tr in zip(axes[0], traces, strict=True):
        pos = tr.position[:, run]
        tgt = tr.target[:, run]
        ax.plot(tgt[:, 0], tgt[:, 1], "k:", lw=1, label="target path")
        ring = np.linspace(0, 2 * np.pi, 100)
        c = tgt[-1]
        ax.plot(
            c[0] + tr.target_distance * np.cos(ring),
            c[1] + tr.target_distance * np.sin(ring),
            "k--",
            lw=0.8,
            label="desired ring",
        )
        for i in range(pos.shape[1]):
            alive = tr.alive[:, run, i]
            ax.plot(pos[:, i, 0], pos[:, i, 1], lw=1.3)
            ax.plot(*pos[0, i, :2], "o", ms=5, color="grey")
            ax.plot(*pos[-1, i, :2], "x" if not alive[-1] else "^", ms=7, color="black")
        ax.plot(*c[:2], "k*", ms=10)
        ax.set_title(f"{tr.planner.upper()} — {scen}")
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.grid(alpha=0.3)
    axes[0][0].legend(loc="best", fontsize=7)
    fig.tight_layout()
    f = out / f"{scen}_trajectories.png"
    fig.savefig(f, dpi=110)
    plt.close(fig)
    files.append(f)

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4))
    for k, tr in enumerate(traces):
        # Known planners keep their colour across figures; others take tab10 by position.
        col = _COLOURS.get(tr.planner, f"C{k % 10}")
        for ax, y in ((a1, tr.d_i), (a2, tr.d_t)):
            ax.plot(tr.time, np.nanmean(y, 1), color=col, label=tr.planner.upper())
            ax.fill_between(tr.time, np.nanmin(y, 1), np.nanmax(y, 1), color=col, alpha=0.15)
    tr = traces[0]
    a1.plot(tr.time, np.nanmean(tr.desired_d_i, 1), "k--", lw=1, label="desired")
    a2.axhline(tr.target_distance, color="k", ls="--", lw=1, label="desired")
    a1.set_title("mean inter-agent distance D_I")
    a2.set_title("mean distance to target D_T")
    for ax in (a1, a2):
        ax.set_xlabel("t (s)")
        ax.set_ylabel("m")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"{scen} ({PAPER_FIGURES.get(scen, '')}), {tr.d_t.shape[1]} runs")
    fig.tight_layout()
    f = out / f"{scen}_distances.png"
    fig.savefig(f, dpi=110)
    plt.close(fig)
    files.append(f)
    return files
