"""Reading a recording back: `load_run` gives the `RunData` arrays `RunRecorder` logged (the
float64 `trace/` layer, the events, the agents' `diag/` series); `verify_recording` runs the
viewer's own loader on a file."""

from __future__ import annotations

import subprocess
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
from numpy.typing import NDArray

from gcs.record.schema import DIAG_SERIES, FRAME_BOOL, FRAME_FLOAT, FRAME_INT, TIMELINE, fit_length
from gcs.record.viewer import rerun_executable
from gcs.trace import BoolArray, FloatArray, IntArray, MissionGeometry, SwarmFrame


@dataclass(frozen=True)
class RunData:
    """A recorded run as arrays; T ticks, N vehicles (row order of `mission.ids`)."""

    mission: MissionGeometry
    times: FloatArray
    """(T,) sim_time of each tick, seconds, increasing."""
    positions: FloatArray
    """(T, N, 2) metres; NaN where a vehicle was missing from a tick."""
    speeds: FloatArray
    headings: FloatArray
    u_speed: FloatArray
    u_heading: FloatArray
    solve_ms: FloatArray
    """(T, N) each; NaN where missing."""
    subswarm: IntArray
    slack_used: BoolArray
    fallback: BoolArray
    """(T, N) each."""
    d_mean: FloatArray
    """(T,) eq. 30 as logged."""
    arcs: list[IntArray] = field(repr=False)
    """Per tick, (M_t, 2) row-index pairs."""
    arc_visible: list[BoolArray] = field(repr=False)
    """Per tick, (M_t,) visibility of each arc."""
    predicted: list[FloatArray] = field(repr=False)
    """Per tick, (N, n_p, 2) predicted positions."""
    events: list[tuple[float, str, str]] = field(default_factory=list, repr=False)
    """(time_s, level, text) of every logged event, in time order."""
    diag: dict[tuple[str, int], tuple[FloatArray, FloatArray]] = field(
        default_factory=dict, repr=False
    )
    """(series, agent id) -> (times, values) of a live run's agent diagnostics, in time order."""

    def diag_series(self, series: str, agent_id: int) -> tuple[FloatArray, FloatArray]:
        """(times, values) of one agent's diagnostic series; empty if it was not recorded."""
        empty = np.zeros(0, dtype=np.float64)
        return self.diag.get((series, agent_id), (empty, empty))

    @property
    def n(self) -> int:
        return int(self.positions.shape[1])

    @property
    def ids(self) -> IntArray:
        return self.mission.ids

    def frame(self, k: int) -> SwarmFrame:
        """Tick `k` as the SwarmFrame that was logged (for metrics computed from a recording)."""
        return SwarmFrame(
            time_s=float(self.times[k]),
            positions=self.positions[k],
            speeds=self.speeds[k],
            headings=self.headings[k],
            u_speed=self.u_speed[k],
            u_heading=self.u_heading[k],
            arcs=self.arcs[k],
            arc_visible=self.arc_visible[k],
            subswarm=self.subswarm[k],
            predicted=self.predicted[k],
            solve_ms=self.solve_ms[k],
            slack_used=self.slack_used[k],
            fallback=self.fallback[k],
            d_mean_m=float(self.d_mean[k]),
        )


def _column_rows(batch: Any, name: str) -> list[NDArray[Any]] | None:
    """The rows of a list-typed component column as numpy arrays, or None if absent."""
    if name not in batch.schema.names:
        return None
    col = batch.column(name)
    return [np.asarray(v if v is not None else []) for v in col.to_pylist()]


def verify_recording(path: str | Path, timeout_s: float = 120.0) -> str:
    """The rerun viewer's own check (`rerun rrd verify`) that a recording loads and every chunk,
    the blueprint's included, is interpreted: what the viewer would do, without a display.
    Returns its report; raises ValueError with it if the check fails."""
    command = [rerun_executable() or "rerun", "rrd", "verify", str(path)]
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=timeout_s)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise ValueError(f"cannot run {' '.join(command)}: {exc}") from exc
    report = (done.stdout + done.stderr).strip()
    if done.returncode != 0:
        raise ValueError(f"{path}: rerun rrd verify failed ({done.returncode}): {report[-2000:]}")
    return report


def load_run(path: str | Path) -> RunData:
    """Read a recording written by `RunRecorder` back into arrays.

    Raises ValueError if the file holds no meshswarm trace. Works on a file whose writer died
    (no footer), as far as the data reached the disk.
    """
    reader = rr.chunk.RrdReader(Path(path))
    mission_row: dict[str, NDArray[Any]] = {}
    frame_rows: dict[str, list[NDArray[Any]]] = {}
    events: list[tuple[float, str, str]] = []
    diag: dict[tuple[str, int], list[tuple[FloatArray, FloatArray]]] = {}
    for chunk in reader.stream():
        entity = chunk.entity_path
        if entity == "/trace/mission":
            batch = chunk.to_record_batch()
            for name in batch.schema.names:
                rows = _column_rows(batch, name)
                if rows and batch.schema.field(name).metadata.get(b"rerun:kind") == b"data":
                    mission_row[name] = rows[-1]
        elif entity == "/trace/frame":
            batch = chunk.to_record_batch()
            n_rows = batch.num_rows
            for name in batch.schema.names:
                if batch.schema.field(name).metadata.get(b"rerun:kind") != b"data":
                    continue
                rows = _column_rows(batch, name)
                if rows is not None:
                    frame_rows.setdefault(name, []).extend(rows)
            # a component absent from a whole chunk (all empty) still has one row per tick
            for name in (*FRAME_FLOAT, *FRAME_INT, *FRAME_BOOL):
                if name not in batch.schema.names:
                    frame_rows.setdefault(name, []).extend([np.zeros(0)] * n_rows)
        elif entity.startswith("/events") and not chunk.is_static:
            events.extend(_read_events(chunk))
        elif entity.startswith("/diag/") and not chunk.is_static:
            series = _read_diag(chunk)
            if series is not None:
                diag.setdefault(series[0], []).append(series[1])
    if "time_s" not in frame_rows and not mission_row:
        raise ValueError(f"{path}: no meshswarm trace (trace/mission, trace/frame) found")
    mission = _mission_from_row(mission_row)
    run = _assemble(mission, frame_rows, sorted(events, key=lambda e: e[0]))
    for key, parts in diag.items():
        times = np.concatenate([t for t, _ in parts])
        values = np.concatenate([v for _, v in parts])
        order = np.argsort(times, kind="stable")
        run.diag[key] = (times[order], values[order])
    return run


def _read_diag(chunk: Any) -> tuple[tuple[str, int], tuple[FloatArray, FloatArray]] | None:
    """((series, agent id), (times, values)) of one `/diag/<series>/<id>` chunk, or None."""
    parts = chunk.entity_path.split("/")
    batch = chunk.to_record_batch()
    names = batch.schema.names
    if len(parts) != 4 or parts[2] not in DIAG_SERIES or not parts[3].isdigit():
        return None
    if TIMELINE not in names or "Scalars:scalars" not in names:
        return None
    t_ns = batch.column(TIMELINE).cast("int64").to_pylist()
    rows = batch.column("Scalars:scalars").to_pylist()
    pairs = [
        (t * 1e-9, float(v[0])) for t, v in zip(t_ns, rows, strict=True) if t is not None and v
    ]
    data = np.array(pairs, dtype=np.float64).reshape(-1, 2)
    return (parts[2], int(parts[3])), (data[:, 0], data[:, 1])


def _read_events(chunk: Any) -> list[tuple[float, str, str]]:
    batch = chunk.to_record_batch()
    names = batch.schema.names
    if TIMELINE not in names or "TextLog:text" not in names:
        return []
    t_ns = batch.column(TIMELINE).cast("int64").to_pylist()
    texts = batch.column("TextLog:text").to_pylist()
    levels = (
        batch.column("TextLog:level").to_pylist()
        if "TextLog:level" in names
        else [None] * len(texts)
    )
    out: list[tuple[float, str, str]] = []
    for t, text, level in zip(t_ns, texts, levels, strict=True):
        if t is None or not text:
            continue
        out.append((t * 1e-9, str(level[0]) if level else "", str(text[0])))
    return out


def _scalar(row: Mapping[str, NDArray[Any]], name: str, default: float) -> float:
    v = row.get(name)
    return float(v[0]) if v is not None and v.size else default


def _mission_from_row(row: Mapping[str, NDArray[Any]]) -> MissionGeometry:
    name = row.get("name")
    return MissionGeometry(
        name=str(name[0]) if name is not None and name.size else "",
        target=np.asarray(row.get("target", np.full(2, np.nan)), dtype=np.float64),
        arrival_radius_m=_scalar(row, "arrival_radius_m", float("nan")),
        obstacles=np.asarray(row.get("obstacles", np.zeros(0)), dtype=np.float64).reshape(-1, 3),
        desired_distance_m=_scalar(row, "desired_distance_m", float("nan")),
        aircraft_radius_m=_scalar(row, "aircraft_radius_m", float("nan")),
        ids=np.asarray(row.get("ids", np.zeros(0)), dtype=np.int64),
    )


def _stack(
    rows: list[NDArray[Any]], order: IntArray, width: int, dtype: type, fill: Any
) -> NDArray[Any]:
    """Per-tick rows (possibly ragged) -> (T, width) padded with `fill`."""
    return np.array([fit_length(rows[k], width, dtype, fill) for k in order], dtype=dtype).reshape(
        len(order), width
    )


def _assemble(
    mission: MissionGeometry,
    rows: dict[str, list[NDArray[Any]]],
    events: list[tuple[float, str, str]],
) -> RunData:
    t_rows = rows.get("time_s", [])
    times = np.array([r[0] if r.size else np.nan for r in t_rows], dtype=np.float64)
    order = np.argsort(times, kind="stable").astype(np.int64)
    times = times[order]
    n_seen = max((r.size // 2 for r in rows.get("positions", [])), default=0)
    n = mission.ids.size if mission.ids.size else n_seen
    if not mission.ids.size:
        mission = MissionGeometry(
            **{**mission.__dict__, "ids": np.arange(1, n + 1, dtype=np.int64)}
        )

    def get(name: str) -> list[NDArray[Any]]:
        r = rows.get(name, [])
        return r + [np.zeros(0)] * (len(t_rows) - len(r))

    positions = _stack(get("positions"), order, 2 * n, np.float64, np.nan).reshape(-1, n, 2)
    per_vehicle = {
        name: _stack(get(name), order, n, np.float64, np.nan)
        for name in ("speeds", "headings", "u_speed", "u_heading", "solve_ms")
    }
    arcs_rows, vis_rows, pred_rows = get("arcs"), get("arc_visible"), get("predicted")
    n_pred = get("n_pred")
    arcs = [np.asarray(arcs_rows[k], dtype=np.int64).reshape(-1, 2) for k in order]
    visible = [
        fit_length(vis_rows[k], arcs[j].shape[0], np.bool_, False) for j, k in enumerate(order)
    ]
    predicted: list[FloatArray] = []
    for k in order:
        n_p = int(n_pred[k][0]) if n_pred[k].size else 0
        p = np.asarray(pred_rows[k], dtype=np.float64)
        predicted.append(
            p.reshape(n, n_p, 2) if n_p and p.size == n * n_p * 2 else np.full((n, 0, 2), np.nan)
        )
    return RunData(
        mission=mission,
        times=times,
        positions=positions,
        speeds=per_vehicle["speeds"],
        headings=per_vehicle["headings"],
        u_speed=per_vehicle["u_speed"],
        u_heading=per_vehicle["u_heading"],
        solve_ms=per_vehicle["solve_ms"],
        subswarm=_stack(get("subswarm"), order, n, np.int64, -1),
        slack_used=_stack(get("slack_used"), order, n, np.bool_, False),
        fallback=_stack(get("fallback"), order, n, np.bool_, False),
        d_mean=np.array(
            [fit_length(get("d_mean_m")[k], 1, np.float64, np.nan)[0] for k in order],
            dtype=np.float64,
        ),
        arcs=arcs,
        arc_visible=visible,
        predicted=predicted,
        events=events,
    )
