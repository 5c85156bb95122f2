"""PNG figures of recorded runs, drawn as in the paper (Bassolillo et al. 2020, figs. 6-31).

`write_figures(run_dir)` reads every `*.rrd` in `run_dir` (through `gcs.record.load_run`), plus
`summary.json` and `packing.json` when present, and writes:

- per run `<run>_trajectories.png`, `<run>_snapshots.png`, `<run>_distances_uav<id>.png` (from
  the first UAV and the last, or those asked for), `<run>_d_mean.png`, `<run>_controls.png`
  (shaded where collision avoidance was active, with the run's smoothness block from
  summary.json);
- once `solve_time_histogram.png` (every recorded MPC solve of every run),
  `smoothness.png` (every run's smoothness block, if summary.json has one) and
  `packing_density.png` (Figure 30) if `packing.json` exists.

The series drawn are computed by the small pure functions of `gcs.figures_series`, which the
tests check.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
from matplotlib.axes import Axes

# Figures are built as plain `Figure` objects, never through pyplot: no global figure state, no
# GUI backend, nothing to close; savefig renders with Agg.
from matplotlib.figure import Figure
from matplotlib.patches import Circle
from numpy.typing import NDArray

from gcs.figures_series import (
    avoiding_series,
    distance_rows,
    distance_series,
    snapshot_indices,
    split_by_mask,
    subswarm_change_indices,
    true_intervals,
    visibility_series,
)
from gcs.record import RunData, load_run
from gcs.trace import FloatArray

_log = logging.getLogger(__name__)

_DPI = 120
_SNAPSHOT_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")


# ---------------------------------------------------------------------------------------------
# Figures (each returns the Figure; `write_figures` saves and closes it)


def _subplots(rows: int = 1, cols: int = 1, **kw: Any) -> tuple[Figure, Any]:
    fig = Figure(figsize=kw.pop("figsize", (8, 5)))
    return fig, fig.subplots(rows, cols, **kw)


def _vehicle_colors(n: int) -> NDArray[np.float64]:
    cmap = matplotlib.colormaps["tab10" if n <= 10 else "turbo"]
    return np.asarray(
        [cmap(i % 10) if n <= 10 else cmap(i / max(n - 1, 1)) for i in range(n)], dtype=np.float64
    )


def _draw_mission(ax: Axes, run: RunData) -> None:
    for x, y, r in run.mission.obstacles:
        ax.add_patch(Circle((x, y), r, facecolor="none", edgecolor="red", linewidth=1.5))
    tgt = run.mission.target
    if np.all(np.isfinite(tgt)):
        ax.plot(tgt[0], tgt[1], marker="*", color="gold", markeredgecolor="k", markersize=14)
        r = run.mission.arrival_radius_m
        if np.isfinite(r) and r > 0:
            ax.add_patch(Circle(tuple(tgt), r, facecolor="none", edgecolor="goldenrod", ls=":"))
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ax.grid(True, alpha=0.3)


def _draw_arcs(ax: Axes, run: RunData, k: int, *, hidden: bool = False) -> None:
    pos = run.positions[k]
    for (i, j), vis in zip(run.arcs[k], run.arc_visible[k], strict=True):
        if vis:
            ax.plot(*pos[[i, j]].T, color="green", linewidth=0.9, zorder=2)
        elif hidden:
            ax.plot(*pos[[i, j]].T, color="grey", linewidth=0.6, ls="--", zorder=1)


def plot_trajectories(run: RunData, snapshots: int = 5) -> Figure:
    """Figs. 6/11/15: tracks, obstacles in red, markers and green DTG arcs at a few instants."""
    fig, ax = _subplots(figsize=(8, 7))
    colors = _vehicle_colors(run.n)
    for i in range(run.n):
        ax.plot(*run.positions[:, i].T, color=colors[i], linewidth=1.0, label=f"UAV {run.ids[i]}")
    for s, k in enumerate(snapshot_indices(run.times, snapshots)):
        _draw_arcs(ax, run, int(k))
        marker = _SNAPSHOT_MARKERS[s % len(_SNAPSHOT_MARKERS)]
        ax.scatter(
            run.positions[k, :, 0],
            run.positions[k, :, 1],
            c=colors,
            marker=marker,
            s=30,
            zorder=3,
            edgecolors="k",
            linewidths=0.4,
        )
        ok = run.positions[k][np.all(np.isfinite(run.positions[k]), axis=1)]
        if ok.size:
            # label beside the swarm, not on it: the markers are what the figure is about
            anchor = (float(ok[:, 0].max()), float(ok[:, 1].mean()))
            ax.annotate(
                f"t={run.times[k]:.0f} s",
                anchor,
                textcoords="offset points",
                xytext=(8, 0),
                ha="left",
                va="center",
                fontsize=8,
                bbox={"boxstyle": "round,pad=0.2", "fc": "white", "ec": "none", "alpha": 0.8},
            )
    _draw_mission(ax, run)
    ax.set_title(f"{run.mission.name}: trajectories and DTG snapshots")
    if run.n <= 12:
        ax.legend(fontsize=7, loc="best")
    return fig


def plot_snapshots(run: RunData, count: int = 6) -> Figure:
    """Figs. 8/12/16: the swarm at the instants its sub-swarms change, coloured by sub-swarm;
    visible arcs green, arcs pruned by an obstacle dashed grey."""
    idx = subswarm_change_indices(run.subswarm, count)
    cols = min(3, max(idx.size, 1))
    rows = int(np.ceil(max(idx.size, 1) / cols))
    fig, axes = _subplots(rows, cols, figsize=(4.2 * cols, 4.0 * rows), squeeze=False)
    palette = matplotlib.colormaps["tab10"]
    for ax, k in zip(axes.flat, idx, strict=False):
        k = int(k)
        _draw_arcs(ax, run, k, hidden=True)
        ax.scatter(
            run.positions[k, :, 0],
            run.positions[k, :, 1],
            c=[palette(int(s) % 10) for s in run.subswarm[k]],
            s=25,
            zorder=3,
            edgecolors="k",
            linewidths=0.4,
        )
        for i in range(run.n):
            ax.annotate(
                str(run.ids[i]),
                run.positions[k, i],
                fontsize=6,
                textcoords="offset points",
                xytext=(3, 3),
            )
        _draw_mission(ax, run)
        groups = np.unique(run.subswarm[k][run.subswarm[k] >= 0]).size
        ax.set_title(f"t={run.times[k]:.1f} s, {groups} sub-swarm(s)", fontsize=9)
        ax.set_aspect("equal", adjustable="box")  # fixed limits below: let the box adapt
        _zoom(ax, run.positions[k], margin=3 * run.mission.desired_distance_m)
    for ax in list(axes.flat)[idx.size :]:
        ax.set_visible(False)
    fig.suptitle(f"{run.mission.name}: swarm snapshots")
    fig.tight_layout()
    return fig


def _zoom(ax: Axes, pos: FloatArray, margin: float) -> None:
    ok = pos[np.all(np.isfinite(pos), axis=1)]
    if ok.size == 0:
        return
    m = margin if np.isfinite(margin) and margin > 0 else 50.0
    lo, hi = ok.min(axis=0) - m, ok.max(axis=0) + m
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])


def plot_distances(run: RunData, ref: int) -> Figure:
    """Figs. 7/13/17: distance of UAV `ref` (row) from every other: solid while the pair is a
    visible DTG arc, dashed grey when not, dashed coloured if never visible; d_bar dotted red."""
    fig, ax = _subplots(figsize=(9, 4.5))
    dist = distance_series(run.positions, ref)
    visible = visibility_series(run.arcs, run.arc_visible, ref, run.n)
    colors = _vehicle_colors(run.n)
    me = run.ids[ref]
    for j in range(run.n):
        if j == ref:
            continue
        label = f"$d_{{{me},{run.ids[j]}}}$"
        if not visible[:, j].any():
            ax.plot(run.times, dist[:, j], ls="--", color=colors[j], label=label + " (never)")
            continue
        on, off = split_by_mask(dist[:, j], visible[:, j])
        ax.plot(run.times, on, ls="-", color=colors[j], label=label)
        ax.plot(run.times, off, ls="--", color="grey", linewidth=0.8)
    ax.axhline(run.mission.desired_distance_m, ls=":", color="red", label=r"$\bar d$")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("distance [m]")
    ax.set_title(f"{run.mission.name}: distances from UAV {me}")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, ncol=2, loc="best")
    return fig


def plot_d_mean(run: RunData) -> Figure:
    """Figs. 9/14/19: d_mean over visible arcs (blue) against d_bar (red dotted)."""
    fig, ax = _subplots(figsize=(9, 4))
    ax.plot(run.times, run.d_mean, color="tab:blue", label=r"$d_{mean}$")
    ax.axhline(run.mission.desired_distance_m, ls=":", color="red", label=r"$\bar d$")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("distance [m]")
    ax.set_title(f"{run.mission.name}: mean distance between visible aircraft")
    ax.grid(True, alpha=0.3)
    ax.legend()
    return fig


SMOOTHNESS_LINES: tuple[tuple[str, str, str], ...] = (
    ("u_psi_sign_changes_per_min", "u_psi sign changes / veh-min", "{:.1f}"),
    ("u_v_sign_changes_per_min", "u_V sign changes / veh-min", "{:.1f}"),
    ("u_psi_sign_changes_per_min_quiet", "  of them while not avoiding", "{:.1f}"),
    ("u_psi_at_limit_share", "u_psi at its limit", "{:.1%}"),
    ("u_v_at_limit_share", "u_V at its bounds", "{:.1%}"),
    ("turn_rate_rms_rps", "turn rate flown, RMS [rad/s]", "{:.2f}"),
    ("accel_along_rms_mps2", "accel. along path, RMS [m/s^2]", "{:.2f}"),
    ("accel_across_rms_mps2", "accel. across path, RMS [m/s^2]", "{:.2f}"),
    ("path_ratio_mean", "path / straight line, mean", "{:.3f}"),
    ("path_ratio_max", "path / straight line, max", "{:.3f}"),
    ("energy_mean_m2ps3", "integral of |a|^2, mean [m^2/s^3]", "{:.0f}"),
    ("avoidance_share", "ticks avoiding", "{:.1%}"),
)
"""(key of the smoothness block, label, format) as the figures show it."""


def smoothness_text(block: Mapping[str, Any]) -> str:
    """The smoothness block as lines of text (figures left out where absent)."""
    lines = []
    for key, label, fmt in SMOOTHNESS_LINES:
        value = block.get(key)
        if isinstance(value, int | float) and np.isfinite(value):
            lines.append(f"{label}: {fmt.format(value)}")
    return "\n".join(lines)


def plot_controls(run: RunData, smoothness: Mapping[str, Any] | None = None) -> Figure:
    """Fig. 10: the TTCAA control signals u_psi and u_V of every vehicle, shaded where at least
    one vehicle was avoiding (a threat constrained in its MPC), over the number avoiding; with
    the run's smoothness block (summary.json) beside it when given."""
    fig, (a1, a2, a3) = _subplots(
        3, 1, figsize=(11 if smoothness else 9, 7), sharex=True,
        gridspec_kw={"height_ratios": [3, 3, 1]},
    )  # fmt: skip
    colors = _vehicle_colors(run.n)
    for i in range(run.n):
        a1.plot(run.times, run.u_heading[:, i], color=colors[i], lw=0.8, label=f"UAV {run.ids[i]}")
        a2.plot(run.times, run.u_speed[:, i], color=colors[i], lw=0.8)
    avoiding = avoiding_series(run).sum(axis=1)
    for a, b in true_intervals(avoiding > 0):
        # from the first avoiding tick to the tick after the last: a lone tick still shows
        start, stop = run.times[a], run.times[min(b, run.times.size - 1)]
        for ax in (a1, a2, a3):
            ax.axvspan(start, stop, color="tab:red", alpha=0.12, lw=0, label="_avoiding")
    a3.step(run.times, avoiding, where="post", color="tab:red", lw=0.9)
    a3.set_ylim(0, max(run.n, 1) + 0.5)
    a1.set_ylabel(r"$u_\psi$ [rad/s]")
    a2.set_ylabel(r"$u_V$ [m/s$^2$]")
    a3.set_ylabel("avoiding", fontsize=8)
    a3.set_xlabel("time [s]  (shaded: a threat constrained in at least one MPC)")
    for a in (a1, a2, a3):
        a.grid(True, alpha=0.3)
    if run.n <= 12:
        a1.legend(fontsize=7, ncol=min(run.n, 5), loc="best")
    a1.set_title(f"{run.mission.name}: control signals")
    if smoothness:
        text = smoothness_text(smoothness)
        if text:
            fig.subplots_adjust(right=0.72)
            fig.text(
                0.74, 0.88, "smoothness\n" + text, va="top", ha="left", fontsize=7.5,
                family="monospace",
                bbox={"boxstyle": "round,pad=0.4", "fc": "white", "ec": "0.7"},
            )  # fmt: skip
    return fig


SMOOTHNESS_PANELS: tuple[tuple[str, tuple[tuple[str, str], ...]], ...] = (
    (
        "sign changes / vehicle-minute",
        (("u_psi_sign_changes_per_min", "$u_\\psi$"), ("u_v_sign_changes_per_min", "$u_V$")),
    ),
    (
        "share of ticks at a limit",
        (("u_psi_at_limit_share", "$u_\\psi$"), ("u_v_at_limit_share", "$u_V$")),
    ),
    ("turn rate flown, RMS [rad/s]", (("turn_rate_rms_rps", ""),)),
    (
        "acceleration flown, RMS [m/s$^2$]",
        (("accel_along_rms_mps2", "along"), ("accel_across_rms_mps2", "across")),
    ),
    ("path / straight line", (("path_ratio_mean", "mean"), ("path_ratio_max", "max"))),
    (r"$\int |a|^2 dt$ per vehicle, mean [m$^2$/s$^3$]", (("energy_mean_m2ps3", ""),)),
)
"""(panel title, (key of the smoothness block, legend label) drawn as bars side by side) of
`smoothness.png`."""


def read_smoothness(summary_path: Path) -> list[tuple[str, str | None, dict[str, Any]]]:
    """(run name, recording, smoothness block) of every run of a summary.json with one."""
    data = json.loads(summary_path.read_text())
    out = []
    for k, run in enumerate(data.get("runs", [])):
        block = run.get("smoothness")
        if isinstance(block, dict):
            name = f"{run.get('scenario', 'run')}-{run.get('seed', k)}"
            recording = run.get("recording")
            out.append((name, recording if isinstance(recording, str) else None, block))
    return out


def plot_smoothness(rows: Sequence[tuple[str, Mapping[str, Any]]]) -> Figure:
    """Every run's smoothness block (summary.json), one bar per run and figure."""
    fig, axes = _subplots(2, 3, figsize=(max(10.0, 0.45 * len(rows) + 8), 6.5), squeeze=False)
    x = np.arange(len(rows))
    for ax, (title, bars) in zip(axes.flat, SMOOTHNESS_PANELS, strict=True):
        width = 0.8 / len(bars)
        for j, (key, label) in enumerate(bars):
            values = [
                float(v) if isinstance(v := block.get(key), int | float) else np.nan
                for _, block in rows
            ]
            ax.bar(x + (j - (len(bars) - 1) / 2) * width, values, width, label=label)
        if bars[0][0].startswith("path_ratio"):
            ax.set_ylim(bottom=1.0)  # a ratio is at least 1: what matters is above it
        ax.set_title(title, fontsize=9)
        ax.set_xticks(x)
        ax.set_xticklabels([name for name, _ in rows], rotation=60, ha="right", fontsize=7)
        ax.grid(True, axis="y", alpha=0.3)
        if len(bars) > 1:
            ax.legend(fontsize=7)
    fig.suptitle("Smoothness of every run (summary.json)")
    fig.tight_layout()
    return fig


@dataclass(frozen=True)
class SolveStats:
    """Per-run MPC solve-time figures from summary.json, milliseconds."""

    name: str
    p50: float
    p99: float
    max: float


def read_solve_stats(summary_path: Path) -> list[SolveStats]:
    """The `mpc_solve_ms` of every run in a summary.json; runs without it are skipped."""
    data = json.loads(summary_path.read_text())
    out = []
    for k, run in enumerate(data.get("runs", [])):
        ms = run.get("mpc_solve_ms")
        if not isinstance(ms, dict):
            continue
        name = f"{run.get('scenario', 'run')}-{run.get('seed', k)}"
        try:
            out.append(SolveStats(name, float(ms["p50"]), float(ms["p99"]), float(ms["max"])))
        except (KeyError, TypeError, ValueError):
            continue
    return out


def plot_solve_histogram(samples: FloatArray, stats: Sequence[SolveStats] = ()) -> Figure:
    """Fig. 31: occurrences of the MPC solve time over all recorded runs; p50/p99/max marked
    (from summary.json when given, else from the samples)."""
    fig, ax = _subplots(figsize=(8, 4.5))
    s = samples[np.isfinite(samples)]
    if s.size:
        ax.hist(s, bins=60, color="tab:blue", alpha=0.8)
        ax.set_yscale("log")
    if stats:
        p50 = float(np.median([x.p50 for x in stats]))
        p99 = max(x.p99 for x in stats)
        worst = max(x.max for x in stats)
        source = "summary.json"
    elif s.size:
        p50, p99, worst = (float(v) for v in np.percentile(s, [50, 99, 100]))
        source = "samples"
    else:
        p50 = p99 = worst = float("nan")
        source = "no data"
    for v, name, style in (
        (p50, "p50", "-"),
        (p99, "p99 (worst run)" if stats else "p99", "--"),
        (worst, "max", ":"),
    ):
        if np.isfinite(v):
            ax.axvline(v, color="k", ls=style, lw=1, label=f"{name} = {v:.3f} ms")
    ax.set_xlabel("MPC solve time [ms]")
    ax.set_ylabel("occurrences")
    ax.set_title(f"MPC solve time, {s.size} solves (marks from {source})")
    ax.grid(True, alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    return fig


@dataclass(frozen=True)
class PackingResult:
    n: int
    density_min: float
    density_max: float
    n_triangles: int | None


def read_packing(path: Path) -> tuple[float, list[PackingResult]]:
    """packing.json -> (desired distance, results sorted by N)."""
    data = json.loads(path.read_text())
    results = [
        PackingResult(
            n=int(r["n"]),
            density_min=float(r["density_min"]),
            density_max=float(r["density_max"]),
            n_triangles=int(r["n_triangles"]) if r.get("n_triangles") is not None else None,
        )
        for r in data.get("results", [])
    ]
    return float(data.get("desired_distance_m", float("nan"))), sorted(results, key=lambda r: r.n)


def plot_packing(desired_distance_m: float, results: Sequence[PackingResult]) -> Figure:
    """Fig. 30: minimum (blue) and maximum (red) packing density of obstacle-free swarms per N."""
    fig, ax = _subplots(figsize=(max(6.0, 0.7 * len(results) + 2), 4.5))
    x = np.arange(len(results))
    w = 0.38
    ax.bar(x - w / 2, [r.density_min for r in results], w, color="tab:blue", label="min")
    ax.bar(x + w / 2, [r.density_max for r in results], w, color="tab:red", label="max")
    ax.axhline(1.0, color="k", lw=0.8, ls=":")
    ax.set_xticks(x)
    ax.set_xticklabels(
        [
            f"{r.n}" + (f"\n$n_\\Delta$={r.n_triangles}" if r.n_triangles is not None else "")
            for r in results
        ],
        fontsize=8,
    )
    ax.set_xlabel("number of aircraft N")
    ax.set_ylabel("packing density")
    ax.set_title(f"Packing density without obstacles ($\\bar d$ = {desired_distance_m:g} m)")
    top = max([r.density_max for r in results] + [1.0])
    ax.set_ylim(0.0, 1.25 * top)  # headroom for the legend above the bars
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(loc="upper center", ncol=2)
    return fig


# ---------------------------------------------------------------------------------------------


def _save(fig: Figure, path: Path, written: list[Path]) -> None:
    fig.savefig(path, dpi=_DPI, bbox_inches="tight")
    written.append(path)


def run_figures(
    run: RunData,
    stem: str,
    out_dir: Path,
    distance_uavs: Sequence[int] | None = None,
    smoothness: Mapping[str, Any] | None = None,
) -> list[Path]:
    """The per-run PNG set, named `<stem>_<figure>.png`; `smoothness`: the run's block of
    summary.json, shown beside its controls."""
    written: list[Path] = []
    if run.times.size == 0 or run.n == 0:
        _log.warning("%s: no frames recorded, no per-run figures", stem)
        return written
    _save(plot_trajectories(run), out_dir / f"{stem}_trajectories.png", written)
    _save(plot_snapshots(run), out_dir / f"{stem}_snapshots.png", written)
    for ref in distance_rows(run.ids, distance_uavs):
        path = out_dir / f"{stem}_distances_uav{run.ids[ref]}.png"
        _save(plot_distances(run, ref), path, written)
    _save(plot_d_mean(run), out_dir / f"{stem}_d_mean.png", written)
    _save(plot_controls(run, smoothness), out_dir / f"{stem}_controls.png", written)
    return written


def write_figures(
    run_dir: Path, out_dir: Path | None = None, distance_uavs: Sequence[int] | None = None
) -> list[Path]:
    """Draw every figure for the runs in `run_dir`; PNGs go to `out_dir` (default
    `run_dir/figures`). `distance_uavs`: agent ids whose distance figures are drawn (default the
    first and the last). Returns the files written. A run that cannot be read is logged and
    skipped, so one bad file does not cost the others their figures."""
    run_dir = Path(run_dir)
    out = Path(out_dir) if out_dir is not None else run_dir / "figures"
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    samples: list[FloatArray] = []
    summary = run_dir / "summary.json"
    smooth = read_smoothness(summary) if summary.is_file() else []
    by_recording = {recording: block for _, recording, block in smooth if recording}
    for rrd in sorted(run_dir.glob("*.rrd")):
        try:
            run = load_run(rrd)
        except Exception as exc:  # a corrupt or foreign file: say so, draw the rest
            _log.warning("%s: not drawn (%s)", rrd.name, exc)
            continue
        samples.append(run.solve_ms.reshape(-1))
        block = by_recording.get(rrd.name)
        written.extend(run_figures(run, rrd.stem, out, distance_uavs, block))
    stats = read_solve_stats(summary) if summary.is_file() else []
    if samples or stats:
        all_samples = np.concatenate(samples) if samples else np.zeros(0)
        _save(plot_solve_histogram(all_samples, stats), out / "solve_time_histogram.png", written)
    if smooth:
        rows = [(name, block) for name, _, block in smooth]
        _save(plot_smoothness(rows), out / "smoothness.png", written)
    packing = run_dir / "packing.json"
    if packing.is_file():
        d_bar, results = read_packing(packing)
        if results:
            _save(plot_packing(d_bar, results), out / "packing_density.png", written)
    return written


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m gcs.figures DIR`: what `swarm-gcs figures DIR` calls."""
    import argparse

    parser = argparse.ArgumentParser(description="Write the paper's figures for recorded runs.")
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--out", type=Path, default=None, help="default: RUN_DIR/figures")
    parser.add_argument(
        "--uav",
        type=int,
        action="append",
        default=None,
        help="agent id whose distance figure is drawn (repeatable; default first and last)",
    )
    args: Any = parser.parse_args(argv)
    if not args.run_dir.is_dir():
        parser.error(f"{args.run_dir}: not a directory")
    for path in write_figures(args.run_dir, args.out, args.uav):
        print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
