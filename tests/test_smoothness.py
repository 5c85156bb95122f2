"""The smoothness block of summary.json (issue 11) where it is made and used: the live ground
station's frames feed it, `aggregate` sums it up for a campaign, a short `swarm-gcs sim` run
writes it with finite values and records the avoidance its figures mark, `swarm-gcs figures`
draws it."""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping
from pathlib import Path
from types import SimpleNamespace
from typing import Any, cast

import numpy as np
import pytest

import agent.vehicle
from agent.bus import wire
from agent.scenario import Scenario, load_scenario, on_sitl_vehicle, scenario_dir
from gcs.cli import main
from gcs.figures import plot_controls
from gcs.figures_series import avoiding_series
from gcs.live import AgentProcesses, DiagLog, LiveRun, MavlinkWatch
from gcs.live.run import _summary
from gcs.metrics import CommandLimits, RunMetrics, Smoothness
from gcs.record import RunRecorder, load_run
from gcs.sim import simulate
from gcs.summary import RunSummary, aggregate, aggregate_smoothness
from tests.support.scenarios import ORIGIN, S1_N3, scenario_toml

SMOOTHNESS_KEYS = set(Smoothness.__annotations__)


def _block(**values: float | None) -> dict[str, float | None]:
    return {key: values.get(key, 1.0) for key in SMOOTHNESS_KEYS}


def test_aggregate_takes_medians_and_the_roughest_run() -> None:
    runs = [
        {"smoothness": _block(u_psi_sign_changes_per_min=v, turn_rate_rms_rps=r)}
        for v, r in ((10.0, 0.3), (50.0, None), (30.0, 0.5))
    ] + [{}]  # a run from before the block: left out
    agg = aggregate_smoothness(cast(list[RunSummary], runs))
    assert set(agg) == SMOOTHNESS_KEYS
    assert agg["u_psi_sign_changes_per_min"] == {"median": 30.0, "max": 50.0}
    assert agg["turn_rate_rms_rps"] == {"median": pytest.approx(0.4), "max": 0.5}
    assert aggregate_smoothness([])["path_ratio_max"] == {"median": None, "max": None}


NO_AGENTS = cast(
    AgentProcesses,
    SimpleNamespace(swarm="test", agents={}, start_agents=lambda *_: None, exited=list),
)
"""Whoever started the agents: no processes, none exited."""


def _diag(k: int, boot_ms: int, command: tuple[float, float], threats: int) -> wire.DiagMessage:
    return wire.DiagMessage(
        id=k, seq=boot_ms, time_boot_ms=boot_ms, status="guiding", tick_ms=1.0, solver_ms=0.1,
        solver_status="solved", slack_used=False, fallback=False, active_constraints=threats,
        visible_neighbours=(), predicted=(), missed_deadlines=0, command=command,
    )  # fmt: skip


def test_a_live_run_measures_its_smoothness_from_what_it_watched() -> None:
    """Three vehicles flying east at 5 m/s, their agents' commands from their diagnostics: agent
    1 flips u_psi every tick and avoids for the first half; agent 2, whose vehicle model allows
    2 m/s^2, commands 2 m/s^2 throughout; agent 3 is not guiding (no command)."""
    scenario = load_scenario(S1_N3)
    watch = MavlinkWatch({}, ORIGIN, bus_watched=[1, 2, 3])
    now = [0.0]
    run = LiveRun(
        scenario, NO_AGENTS, cast(Any, None), watch, DiagLog(), cast(RunRecorder, None), None,
        RunMetrics(aircraft_radius=scenario.params.aircraft_radius_m), clock=lambda: now[0],
    )  # fmt: skip
    run.t0_ms = 0
    run.vehicle_models[2] = wire.VehicleMessage(2, "test", {}, 2.0, 5.0, 30.0, 10.0, 0.6)
    ticks = 31
    for tick in range(ticks):
        now[0] = 0.2 * tick
        run.time_s = 0.2 * tick
        positions = np.array([[5.0 * now[0], 50.0 * k] for k in range(3)])
        for k, v in watch.vehicles.items():
            v.xyz, v.speed, v.heading = (*positions[k - 1], 30.0), 5.0, 0.0
        boot_ms = round(1000 * now[0])
        run.diags.add(_diag(1, boot_ms, (0.0, 0.5 * (-1) ** tick), int(tick < 15)), now[0])
        run.diags.add(_diag(2, boot_ms, (2.0, 0.0), 0), now[0])
        run.frame(positions)
    block = _summary(scenario, 0, 1.0, run, run.diags, run.metrics, "timeout", "")["smoothness"]
    minutes = 6.0 / 60.0
    assert block["vehicle_minutes"] == pytest.approx(2 * minutes)  # agent 3 commanded nothing
    assert block["u_psi_sign_changes_per_min"] == pytest.approx(30 / (2 * minutes))
    # quiet: agent 1's 15 intervals from tick 15 on, agent 2's 30
    assert block["u_psi_sign_changes_per_min_quiet"] == pytest.approx(15 / (45 * 0.2 / 60.0))
    assert block["avoidance_share"] == pytest.approx(15 / (2 * ticks))
    assert block["u_v_at_limit_share"] == pytest.approx(0.5)  # agent 2, at its own bound
    assert block["turn_rate_rms_rps"] == 0.0  # flown straight, whatever was commanded
    assert block["path_ratio_max"] == pytest.approx(1.0)


class _Sink:
    """Frames counted; diagnostics kept if `diags` is (a recorder's `log_diag`)."""

    def __init__(self) -> None:
        self.frames = 0

    def log_mission(self, mission: Any) -> None:
        return None

    def log_frame(self, frame: Any) -> None:
        self.frames += 1


class _DiagSink(_Sink):
    def __init__(self) -> None:
        super().__init__()
        self.diags: list[tuple[float, int, dict[str, float]]] = []

    def log_diag(self, time_s: float, agent_id: int, values: Mapping[str, float]) -> None:
        self.diags.append((time_s, agent_id, dict(values)))


def test_the_simulator_gives_a_diagnostics_sink_each_agents_threats(tmp_path: Path) -> None:
    path = tmp_path / "tiny.toml"
    tiny = scenario_toml(
        "tiny", 2.0, (0.0, 400.0), 20.0, n=3, start=(0.0, 0.0), start_radius_m=20.0,
        obstacles=[(0.0, 45.0, 10.0)],
    )  # fmt: skip
    path.write_text(tiny)
    scenario = load_scenario(path)
    plain, with_diags = _Sink(), _DiagSink()
    first = simulate(scenario, 0, plain).summary
    second = simulate(scenario, 0, with_diags).summary
    assert plain.frames == with_diags.frames == 10
    assert [(t, k) for t, k, _ in with_diags.diags] == [
        (pytest.approx(0.2 * tick), k) for tick in range(10) for k in (1, 2, 3)
    ]
    assert all("active_constraints" in values for _, _, values in with_diags.diags)
    assert any(values["active_constraints"] >= 1 for _, _, values in with_diags.diags)
    assert first["smoothness"] == second["smoothness"]
    assert first["smoothness"]["avoidance_share"] == pytest.approx(
        np.mean([values["active_constraints"] > 0 for _, _, values in with_diags.diags])
    )


SHORT = scenario_toml(
    "short", 16.0, (0.0, 400.0), 20.0, n=4, start=(0.0, 0.0), start_radius_m=40.0,
    obstacles=[(10.0, 90.0, 15.0)],
)  # fmt: skip


@pytest.mark.slow
def test_a_sim_run_writes_the_block_and_figures_draw_it(tmp_path: Path) -> None:
    scenario = tmp_path / "short.toml"
    scenario.write_text(SHORT)
    out = tmp_path / "out"
    assert main(["sim", str(scenario), "--seed", "1", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    (row,) = summary["runs"]
    block = row["smoothness"]
    assert set(block) == SMOOTHNESS_KEYS
    for key, value in block.items():
        assert isinstance(value, float) and math.isfinite(value), (key, value)
    assert block["vehicle_minutes"] == pytest.approx(4 * 16.0 / 60.0, rel=0.02)
    assert 0.0 < block["avoidance_share"] < 1.0  # the start and the obstacle, not the whole way
    assert block["path_ratio_mean"] >= 1.0 and block["energy_mean_m2ps3"] > 0.0
    assert (
        aggregate(cast(list[RunSummary], summary["runs"]))["smoothness"]
        == summary["aggregate"]["smoothness"]
    )
    # The recording carries each agent's constrained threats on the frames' times...
    run = load_run(out / row["recording"])
    for agent_id in run.ids:
        times, _ = run.diag_series("active_constraints", int(agent_id))
        np.testing.assert_allclose(times, run.times)
    avoiding = avoiding_series(run)
    assert np.mean(avoiding) == pytest.approx(block["avoidance_share"], abs=1e-9)
    # ...which the controls figure shades, beside the block
    fig = plot_controls(run, block)
    u_psi_axes = fig.axes[0]
    assert len(u_psi_axes.patches) >= 1
    assert any("sign changes" in text.get_text() for text in fig.texts)
    assert main(["figures", str(out)]) == 0
    figures = out / "figures"
    for name in ("smoothness.png", f"{Path(row['recording']).stem}_controls.png"):
        assert (figures / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_ten_vehicles_fly_without_command_chatter() -> None:
    """The chatter of issue 11 (u_psi bang-banging at its limits, 61 sign changes per
    vehicle-minute on s1_n10 with the paper's eq. 8) must not return: the first 60 s of s1_n10
    seed 0, the mesh forming and then flying, on the ideal vehicle."""
    scenario = load_scenario(scenario_dir() / "s1_n10.toml")
    short = dataclasses.replace(scenario, duration_s=60.0)
    smooth, rough = _chatter_with_and_without_inertia(short)
    assert rough > 3.0 * smooth


@pytest.mark.slow
def test_ten_lagging_vehicles_fly_without_command_chatter(monkeypatch: pytest.MonkeyPatch) -> None:
    """The same on the SITL's ArduCopter (the live chain's 0.2 s delay, compensated), where a
    share of the heading inertia holds to the last demand and the swarm term does not pull
    backwards (`agent.vehicle.tuned_for`): the whole of s1_n10 seed 0 measured 4.9 sign changes
    per vehicle-minute with both, 10.1 with the paper's eq. 8 and field (c = 0 and the full
    backward pull; c = 0 alone: 6.2, the cut removes the flips of a backward-pointing field
    too)."""
    scenario = load_scenario(scenario_dir() / "s1_n10.toml")
    lagging = on_sitl_vehicle(scenario, 0.2, compensate_delay=True)
    smooth, rough = _chatter_with_and_without_inertia(lagging, must_arrive=True, paper=monkeypatch)
    assert rough > 1.5 * smooth


def _chatter_with_and_without_inertia(
    scenario: Scenario, must_arrive: bool = False, paper: pytest.MonkeyPatch | None = None
) -> tuple[float, float]:
    """u_psi sign changes per vehicle-minute of seed 0 flown as shipped, held to issue 11's bars
    (<= 8, flown turn rate <= 0.35 rad/s RMS), and flown with the paper's eq. 8 (c = 0); given
    `paper`, with the paper's field on a lagging vehicle too (its full backward pull)."""
    flown = simulate(scenario, 0).summary
    assert flown["arrived"] or not must_arrive, flown
    smooth = flown["smoothness"]
    assert smooth["u_psi_sign_changes_per_min"] is not None
    assert smooth["u_psi_sign_changes_per_min"] <= 8.0, smooth
    assert smooth["turn_rate_rms_rps"] is not None and smooth["turn_rate_rms_rps"] <= 0.35, smooth
    eq8 = dataclasses.replace(
        scenario, params=dataclasses.replace(scenario.params, heading_inertia=0.0)
    )
    if paper is not None:
        paper.setattr(agent.vehicle, "LAGGING_BACKWARD_SHARE", 1.0)
    rough = simulate(eq8, 0).summary["smoothness"]["u_psi_sign_changes_per_min"]
    assert rough is not None
    return float(smooth["u_psi_sign_changes_per_min"]), float(rough)


def test_a_run_that_ended_before_its_first_tick_has_no_smoothness_to_report() -> None:
    # A live run stopped in preflight: per-vehicle command bounds, but not one tick flown.
    params = load_scenario(S1_N3).params
    limits = CommandLimits.stacked([CommandLimits.of(params, accel) for accel in (2.0, 3.0, 4.0)])
    block = RunMetrics(aircraft_radius=params.aircraft_radius_m).smoothness(limits)
    assert block["vehicle_minutes"] == 0.0
    assert all(v is None for k, v in block.items() if k != "vehicle_minutes"), block
