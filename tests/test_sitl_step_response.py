"""The built-in SITL's ArduCopter velocity loop against the real firmware's recorded step
responses (../shared/arducopter/step_*.txt): a 5 m/s step from a hover, then two 90 degree
turns at speed, each held 8 s with setpoints at 10 Hz, under four parameter sets. The SITL,
given the same parameters through its own parameter table, must reach 63 % and 90 % of each
change within 15 % of the times the firmware took."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from sitl import dynamics
from sitl.params import ARDUPILOT, ParamStore

DATA = Path(__file__).resolve().parents[2] / "shared" / "arducopter"
PHASE = re.compile(
    r"phase \d+ setpoint e=(?P<e>-?[\d.]+) n=(?P<n>-?[\d.]+): .*?63% after (?P<t63>[\d.]+), "
    r"90% after (?P<t90>[\d.]+) s"
)
RECORDINGS = {
    "step_stock.txt": {},
    "step_wpnav_accel500.txt": {"WPNAV_ACCEL": 500.0},
    "step_wpnav_accel500_psc_jerk_xy20.txt": {"WPNAV_ACCEL": 500.0, "PSC_JERK_XY": 20.0},
    "step_wpnav_accel1000_psc_jerk_xy20.txt": {"WPNAV_ACCEL": 1000.0, "PSC_JERK_XY": 20.0},
}
TOLERANCE = 0.15
HOLD_S = 8.0
SETPOINT_PERIOD_S = 0.1
PHYSICS_DT = 0.02


@dataclass(frozen=True)
class Phase:
    setpoint: tuple[float, float]
    """(east, north) m/s."""
    t63_s: float
    t90_s: float


def recorded_phases(name: str) -> list[Phase]:
    path = DATA / name
    if not path.exists():
        pytest.skip(f"recorded ArduCopter data not found at {path}")
    return [
        Phase((float(m["e"]), float(m["n"])), float(m["t63"]), float(m["t90"]))
        for m in PHASE.finditer(path.read_text())
    ]


def sitl_rise_times(overrides: dict[str, float], phases: list[Phase]) -> list[tuple[float, float]]:
    """63 % and 90 % times of each phase, flown by the SITL's closed loop with its parameters."""
    params = ParamStore(1, overrides, ARDUPILOT)
    model = dynamics.FleetModel([params.limits()], [params.gains()])
    state = dynamics.FleetState.zeros(1)
    state.alt[:] = 20.0
    commands = dynamics.FleetCommands.hold(1)
    commands.motors_on[:] = True
    commands.alt_target[:] = 20.0
    steps_per_setpoint = round(SETPOINT_PERIOD_S / PHYSICS_DT)
    times = []
    for phase in phases:
        start = dynamics.snapshot(state, 0)
        v0 = np.array([start.vel_east, start.vel_north])
        goal = np.array(phase.setpoint)
        change = float(np.linalg.norm(goal - v0))
        reached: dict[float, float] = {}
        for k in range(round(HOLD_S / PHYSICS_DT)):
            if k % steps_per_setpoint == 0:
                commands.vel_east[:], commands.vel_north[:] = phase.setpoint
            state = dynamics.step(state, commands, model, PHYSICS_DT)
            snap = dynamics.snapshot(state, 0)
            left = float(np.linalg.norm(goal - (snap.vel_east, snap.vel_north)))
            for share in (0.63, 0.90):
                if share not in reached and 1.0 - left / change >= share:
                    reached[share] = (k + 1) * PHYSICS_DT
        times.append((reached.get(0.63, math.inf), reached.get(0.90, math.inf)))
    return times


@pytest.mark.parametrize(
    "name",
    [
        "step_stock.txt",
        "step_wpnav_accel500.txt",
        "step_wpnav_accel500_psc_jerk_xy20.txt",
        "step_wpnav_accel1000_psc_jerk_xy20.txt",
    ],
)
def test_sitl_velocity_steps_rise_like_the_real_firmware(name: str) -> None:
    phases = recorded_phases(name)
    assert len(phases) == 3  # from a hover, then two turns at speed
    flown = sitl_rise_times(RECORDINGS[name], phases)
    for phase, (t63, _) in zip(phases, flown, strict=True):
        assert t63 == pytest.approx(phase.t63_s, rel=TOLERANCE), (name, phase, t63)
    for phase, (_, t90) in zip(phases, flown, strict=True):
        assert t90 == pytest.approx(phase.t90_s, rel=TOLERANCE), (name, phase, t90)


def test_a_ground_station_changing_the_parameters_changes_the_flight() -> None:
    phases = recorded_phases("step_stock.txt")[:1]
    stock = sitl_rise_times({}, phases)[0]
    brisk = sitl_rise_times({"WPNAV_ACCEL": 500.0, "PSC_JERK_XY": 20.0}, phases)[0]
    assert brisk[0] < 0.7 * stock[0] and brisk[1] < 0.7 * stock[1]


def test_the_cascade_gains_and_the_drag_are_the_ground_stations_to_change_too() -> None:
    """The last tenth of a step is the integrator learning the drag: a weaker PSC_VELXY_I
    creeps to 90 % later, and an airframe without drag (SIM_DRAG 0) gets there sooner."""
    phases = recorded_phases("step_stock.txt")[:1]
    stock = sitl_rise_times({}, phases)[0]
    weak_integrator = sitl_rise_times({"PSC_VELXY_I": 0.2}, phases)[0]
    no_drag = sitl_rise_times({"SIM_DRAG": 0.0}, phases)[0]
    assert weak_integrator[1] > 1.1 * stock[1]
    assert no_drag[1] < 0.95 * stock[1]
