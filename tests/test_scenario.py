"""Scenario loading: the shipped files, the random start, and every kind of refusal."""

from __future__ import annotations

import dataclasses
import itertools
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from agent import scenario as scenario_module
from agent.guidance.params import ConfigError, GuidanceParams, build_dataclass
from agent.scenario import (
    Scenario,
    SwarmSpec,
    default_config_path,
    initial_states,
    load_scenario,
    scenario_dir,
    shipped_scenarios,
)
from agent.vehicle import HEADING, SPEED, VehicleLimits, X, Y
from tests.support.scenarios import scenario_toml

SHIPPED = shipped_scenarios()
SEEDS = range(10)

BASE = scenario_toml(
    "t", 100.0, (500.0, 900.0), 30.0, n=3, start=(500.0, 100.0), start_radius_m=30.0,
    obstacles=[(500.0, 500.0, 50.0)],
)  # fmt: skip
"""Edited by text in the cases below: every number is written as a float."""


def write(tmp_path: Path, text: str, name: str = "case.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_shipped_set() -> None:
    assert scenario_dir().is_dir()
    assert [p.stem for p in SHIPPED] == ["s1_n10", "s1_n3", "s1_n5", "s2_n10", "s3_n10"]


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_shipped_scenario_loads_and_fits_the_box(path: Path) -> None:
    scenario = load_scenario(path)
    assert scenario.name == path.stem
    assert scenario.swarm.n == int(path.stem.rsplit("_n", 1)[1])
    assert path.read_text().startswith("# Scenario #")
    assert scenario.params == GuidanceParams()  # the shipped files override nothing yet
    assert scenario.obstacles
    assert all(0.0 <= c <= 1000.0 for c in scenario.target)
    for o in scenario.obstacles:
        x, y = o.center
        assert x - o.radius >= 0.0 and x + o.radius <= 1000.0
        assert y - o.radius >= 0.0 and y + o.radius <= 1000.0
    assert scenario.obstacle_array.shape == (len(scenario.obstacles), 3)


def test_s3_field_layout() -> None:
    scenario = load_scenario(scenario_dir() / "s3_n10.toml")
    field = scenario.obstacles[3:]
    assert 11 <= len(field) <= 12
    assert all(12.0 <= o.radius <= 18.0 for o in field)
    for a, b in itertools.combinations(scenario.obstacles, 2):
        assert math.dist(a.center, b.center) - a.radius - b.radius >= 45.0


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_initial_states_honour_the_start_rules(path: Path) -> None:
    scenario = load_scenario(path)
    swarm = scenario.swarm
    assert swarm.start is not None and swarm.start_radius_m is not None
    body = scenario.params.aircraft_radius_m
    for seed in SEEDS:
        states = initial_states(scenario, seed)
        assert states.shape == (swarm.n, 4)
        xy = states[:, [X, Y]]
        assert np.all(np.hypot(*(xy - swarm.start).T) <= swarm.start_radius_m)
        for p, q in itertools.combinations(xy, 2):
            assert math.dist(p, q) >= swarm.min_separation_m
        for o in scenario.obstacles:
            assert np.all(np.hypot(*(xy - o.center).T) >= o.radius + body)
        np.testing.assert_allclose(states[:, SPEED], scenario.params.cruise_speed_mps)
        to_target = np.asarray(scenario.target) - xy
        np.testing.assert_allclose(
            states[:, HEADING], np.arctan2(to_target[:, 1], to_target[:, 0])
        )


def test_initial_states_deterministic_per_seed_and_different_across_seeds() -> None:
    scenario = load_scenario(scenario_dir() / "s1_n5.toml")
    np.testing.assert_array_equal(initial_states(scenario, 7), initial_states(scenario, 7))
    assert not np.allclose(initial_states(scenario, 7), initial_states(scenario, 8))


def test_explicit_positions_heading_speed_and_sim_geo(tmp_path: Path) -> None:
    text = BASE.replace(
        'start = [500.0, 100.0]\nstart_radius_m = 30.0',
        "positions = [[480, 100], [520, 100], [500, 135]]\nheading_deg = 90\nspeed_mps = 4",
    )
    text += "[sim]\ncomm_range_m = inf\nlatency_s = 0.1\n[geo]\norigin = [45.0, 9.0, 120]\n"
    text += "[params]\nk_target = 0.5\n[vehicle]\nturn_rate_max_rps = 1.0\n"
    scenario = load_scenario(write(tmp_path, text))
    states = initial_states(scenario, 0)
    np.testing.assert_array_equal(states, initial_states(scenario, 1))  # seed not used
    np.testing.assert_allclose(states[:, [X, Y]], [[480, 100], [520, 100], [500, 135]])
    np.testing.assert_allclose(states[:, HEADING], math.pi / 2)
    np.testing.assert_allclose(states[:, SPEED], 4.0)
    assert scenario.sim.comm_range_m == math.inf and scenario.sim.latency_s == 0.1
    assert scenario.geo.origin == (45.0, 9.0, 120.0) and scenario.geo.altitude_m == 20.0
    assert scenario.params.k_target == 0.5
    assert scenario.params.k_repulsive == GuidanceParams().k_repulsive  # from the defaults
    assert scenario.vehicle.turn_rate_max_rps == 1.0


def test_defaults_file_agrees_with_the_dataclasses() -> None:
    with default_config_path().open("rb") as file:
        doc = tomllib.load(file)
    assert set(doc) == {"params", "vehicle"}
    for cls, key in ((GuidanceParams, "params"), (VehicleLimits, "vehicle")):
        names = [f.name for f in dataclasses.fields(cls)]
        assert sorted(doc[key]) == sorted(names), f"[{key}] must list every {cls.__name__} field"
        built, default = build_dataclass(cls, doc[key], key), cls()
        for name in names:
            assert getattr(built, name) == getattr(default, name), f"[{key}] {name}"


def test_sampler_gives_up_clearly(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(scenario_module, "_DRAWS_PER_VEHICLE", 1)
    monkeypatch.setattr(scenario_module, "_RESTARTS", 1)
    crowded = Scenario(
        name="crowded", duration_s=10.0, target=(0.0, 500.0), arrival_radius_m=10.0,
        swarm=SwarmSpec(n=10, start=(0.0, 0.0), start_radius_m=40.0),
    )
    with pytest.raises(ConfigError, match="start_radius_m"):
        initial_states(crowded, 0)


def test_single_aircraft_in_a_small_disc() -> None:
    lone = Scenario(
        name="lone", duration_s=10.0, target=(0.0, 500.0), arrival_radius_m=10.0,
        swarm=SwarmSpec(n=1, start=(0.0, 0.0), start_radius_m=1.0),
    )
    assert initial_states(lone, 0).shape == (1, 4)


TABLE_SWARM = 'start = [500.0, 100.0]\nstart_radius_m = 30.0'
# (case, edit: (old, new) replaced in BASE or a string appended, the key the message must name)
BAD: list[tuple[str, tuple[str, str] | str, str]] = [
    ("unknown top-level key", ("arrival_radius_m = 30.0", "arrival_radius_m = 30.0\ncolour = 1"),
     "colour"),
    ("unknown top-level key", ("name = ", "nmae = 1\nname = "), "nmae"),
    ("unknown swarm key", ("n = 3", "n = 3\nspeeed = 4"), "speeed"),
    ("unknown params key", "[params]\nk_targte = 1.0\n", "k_targte"),
    ("unknown vehicle key", "[vehicle]\nmass = 1.0\n", "mass"),
    ("unknown sim key", "[sim]\nlag = 1.0\n", "lag"),
    ("unknown geo key", "[geo]\nheight = 1.0\n", "height"),
    ("unknown obstacle key", ("radius = 50.0", "radius = 50.0\nheight = 3"), "height"),
    ("missing name", ('name = "t"\n', ""), "name"),
    ("missing target", ("target = [500.0, 900.0]\n", ""), "target"),
    ("missing swarm", ("[swarm]\nn = 3\n" + TABLE_SWARM, ""), "swarm"),
    ("missing n", ("n = 3\n", ""), "n"),
    ("missing radius", ("radius = 50.0", ""), "radius"),
    ("missing start radius", ("start_radius_m = 30.0", ""), "start_radius_m"),
    ("wrong type n", ("n = 3", 'n = "three"'), "n"),
    ("float n", ("n = 3", "n = 3.0"), "n"),
    ("wrong type duration", ("duration_s = 100.0", "duration_s = true"), "duration_s"),
    ("short target", ("target = [500.0, 900.0]", "target = [500.0]"), "target"),
    ("wrong type radius", ("radius = 50.0", 'radius = "big"'), "radius"),
    ("wrong type param", "[params]\ncruise_speed_mps = 'fast'\n", "cruise_speed_mps"),
    ("backward share above 1", "[params]\nswarm_backward_share = 1.5\n", "swarm_backward_share"),
    ("negative backward share", "[params]\nswarm_backward_share = -0.1\n",
     "swarm_backward_share"),
    ("negative full backward pull range", "[params]\nbackward_pull_full_within_m = -1.0\n",
     "backward_pull_full_within_m"),
    ("swarm not a table", ("[swarm]\nn = 3\n" + TABLE_SWARM, "swarm = 3"), "swarm"),
    ("obstacles not an array", ("[[obstacles]]", "[obstacles]"), "obstacles"),
    ("negative radius", ("radius = 50.0", "radius = -5.0"), "radius"),
    ("zero n", ("n = 3", "n = 0"), "n"),
    ("negative duration", ("duration_s = 100.0", "duration_s = -1.0"), "duration_s"),
    ("zero arrival radius", ("arrival_radius_m = 30.0", "arrival_radius_m = 0"),
     "arrival_radius_m"),
    ("positions count", (TABLE_SWARM, "positions = [[400, 100], [450, 100]]"), "positions"),
    ("positions and start", ("n = 3", "n = 3\npositions = [[1, 1], [50, 1], [99, 1]]"),
     "positions"),
    ("positions too close", (TABLE_SWARM, "positions = [[0, 0], [5, 0], [90, 0]]"), "positions"),
    ("position in obstacle", (TABLE_SWARM, "positions = [[0, 0], [500, 520], [90, 0]]"),
     "positions"),
    ("target in obstacle", ("target = [500.0, 900.0]", "target = [510.0, 480.0]"), "target"),
    ("start disc on obstacle", ("start = [500.0, 100.0]", "start = [500.0, 430.0]"), "start"),
    ("start disc too small", ("start_radius_m = 30.0", "start_radius_m = 5.0"), "start_radius_m"),
    ("separation below body", ("n = 3", "n = 3\nmin_separation_m = 4.0"), "min_separation_m"),
    ("speed above vehicle", ("n = 3", "n = 3\nspeed_mps = 30.0"), "speed_mps"),
    ("loss probability", "[sim]\nloss_probability = 1.5\n", "loss_probability"),
    ("negative latency", "[sim]\nlatency_s = -0.1\n", "latency_s"),
    ("zero comm range", "[sim]\ncomm_range_m = 0.0\n", "comm_range_m"),
    ("nan comm range", "[sim]\ncomm_range_m = nan\n", "comm_range_m"),
    ("negative jitter", "[sim]\njitter_s = -0.1\n", "jitter_s"),
    ("zero bandwidth", "[sim]\nbandwidth_bps = 0.0\n", "bandwidth_bps"),
    ("peer clock", "[sim]\npeer_clock = 'gps'\n", "peer_clock"),
    ("links not tables", "[sim]\nlinks = [1, 2]\n", "links"),
    ("link without ids", "[[sim.links]]\nloss_probability = 0.3\n", "ids"),
    ("link sets nothing", "[[sim.links]]\nids = [1]\n", "ids"),
    ("link unknown key", "[[sim.links]]\nids = [1]\nloss = 0.3\n", "loss"),
    ("link loss", "[[sim.links]]\nids = [1]\nloss_probability = 1.3\n", "loss_probability"),
    ("link bandwidth", "[[sim.links]]\nids = [2]\nbandwidth_bps = -5.0\n", "bandwidth_bps"),
    ("link id zero", "[[sim.links]]\nids = [0]\nlatency_s = 0.3\n", "ids"),
    ("link id beyond n", "[[sim.links]]\nids = [2, 4]\nlatency_s = 0.3\n", "ids"),
    ("link id twice", "[[sim.links]]\nids = [2, 2]\nlatency_s = 0.3\n", "ids"),
    ("link ids in two tables",
     "[[sim.links]]\nids = [2]\nlatency_s = 0.3\n[[sim.links]]\nids = [3, 2]\njitter_s = 0.1\n",
     "links"),
    ("latitude", "[geo]\norigin = [95.0, 14.0, 0.0]\n", "origin"),
    ("param range", "[params]\nspeed_min_mps = 6.0\n", "cruise_speed_mps"),
    # A mission's guidance an agent could not build or tick (found by the fuzz campaign).
    ("huge horizon", "[params]\nhorizon_steps = 1000000\n", "horizon_steps"),
    ("huge polygon", "[params]\nspeed_polygon_sides = 10000000\n", "speed_polygon_sides"),
    ("huge threat count", "[params]\nmax_threats = 1000000000\n", "max_threats"),
    ("tick too short", "[params]\nsample_period_s = 1e-9\n", "sample_period_s"),
    ("gain not finite", "[params]\nk_target = inf\n", "k_target"),
    ("weight not finite", "[params]\nq_weights = [10.0, 10.0, nan, 10.0]\n", "q_weights"),
    # VehicleLimits words its own message; the key is named without quotes.
    ("vehicle range", "[vehicle]\naccel_min_mps2 = 1.0\n", "need accel_min_mps2 < 0"),
    ("solver name", "[params]\nsolver = 'gurobi'\n", "solver"),
    ("unknown agent key", "[agent]\nargv = []\n", "argv"),
    ("agent args not an array", "[agent]\nargs = '--stream-rate 10'\n", "args"),
    ("agent arg not a string", "[agent]\nargs = ['--stream-rate', 10]\n", "args"),
    ("agent not a table", "agent = 1\n", "agent"),
]
# Extra agent arguments that would break the launcher's wiring of each agent.
for _arg in ("--id", "--mavlink=tcp:1.2.3.4:5760", "--swarm", "--zenoh-connect", "--zenoh-mode",
             "--zenoh-listen=tcp/0.0.0.0:1", "--zenoh-config", "--zen", "--mav", "--target-system",
             "--mission", "-h", "--help", "--he", "--", ""):  # fmt: skip
    BAD.append((f"agent arg {_arg!r}", f"[agent]\nargs = ['--stream-rate', '10', '{_arg}']\n",
                "args"))  # fmt: skip


@pytest.mark.parametrize(("edit", "key"), [(e, k) for _, e, k in BAD], ids=[b[0] for b in BAD])
def test_bad_input_is_refused_naming_file_and_key(
    tmp_path: Path, edit: tuple[str, str] | str, key: str
) -> None:
    if isinstance(edit, str):
        text = BASE + edit
    else:
        assert edit[0] in BASE, edit
        text = BASE.replace(edit[0], edit[1], 1)
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_scenario(path)
    assert path.name in str(err.value)
    needle = key if " " in key else f"'{key}'"
    assert needle in str(err.value)


def test_sim_links_load(tmp_path: Path) -> None:
    text = BASE + (
        "[sim]\nlatency_s = 0.2\njitter_s = 0.05\nloss_probability = 0.1\nbandwidth_bps = inf\n"
        'peer_clock = "own"\n'
        "[[sim.links]]\nids = [2, 3]\nloss_probability = 0.3\nbandwidth_bps = 250e3\n"
        "[[sim.links]]\nids = [1]\nlatency_s = 1\n"
    )
    sim = load_scenario(write(tmp_path, text)).sim
    assert (sim.latency_s, sim.jitter_s, sim.loss_probability) == (0.2, 0.05, 0.1)
    assert sim.bandwidth_bps == math.inf and sim.peer_clock == "own"
    assert [link.ids for link in sim.links] == [(2, 3), (1,)]
    assert sim.links[0].loss_probability == 0.3 and sim.links[0].bandwidth_bps == 250e3
    assert sim.links[0].latency_s is None and sim.links[1].latency_s == 1.0
    assert load_scenario(write(tmp_path, BASE)).sim.links == ()


def test_base_case_loads(tmp_path: Path) -> None:
    assert load_scenario(write(tmp_path, BASE)).swarm.n == 3


def test_unreadable_and_malformed_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"missing\.toml"):
        load_scenario(tmp_path / "missing.toml")
    with pytest.raises(ConfigError, match=r"broken\.toml"):
        load_scenario(write(tmp_path, "name = ", "broken.toml"))


def test_a_bad_defaults_file_is_blamed(tmp_path: Path) -> None:
    scenario_path = write(tmp_path, BASE)
    defaults = write(tmp_path, "[params]\nk_targte = 1.0\n", "my_defaults.toml")
    with pytest.raises(ConfigError, match=r"my_defaults\.toml.*'k_targte'"):
        load_scenario(scenario_path, defaults)
    defaults = write(tmp_path, "[swarm]\nn = 1\n", "my_defaults.toml")
    with pytest.raises(ConfigError, match=r"my_defaults\.toml.*'swarm'"):
        load_scenario(scenario_path, defaults)
    defaults = write(tmp_path, "[params]\nk_target = 1.0\n", "my_defaults.toml")
    assert load_scenario(scenario_path, defaults).params.k_target == 1.0


def test_agent_table_args_reach_every_agents_command_line(tmp_path: Path) -> None:
    from gcs.cli import with_agent_args
    from gcs.launch import SwarmLauncher

    text = BASE + "[agent]\nargs = ['--abort-action', 'land', '--stream-rate=10']\n"
    scenario = load_scenario(write(tmp_path, text))
    assert scenario.agent.args == ("--abort-action", "land", "--stream-rate=10")
    assert load_scenario(write(tmp_path, BASE)).agent.args == ()  # optional
    # The command line's --agent-arg values come after the scenario's, refused alike.
    scenario = with_agent_args(scenario, ["--velocity-lag", "0.5", "--abort-action", "rtl"])
    with pytest.raises(ConfigError, match="--agent-arg='--zenoh-listen=x' is refused"):
        with_agent_args(scenario, ["--zenoh-listen=x"])
    attach = ("tcp:127.0.0.1:5760", "tcp:127.0.0.1:5770", "tcp:127.0.0.1:5780")
    launcher = SwarmLauncher(
        tmp_path, "sw", scenario, 1.0, 0, agent_args=("--abort-action", "hold"), attach=attach
    )
    argv = launcher.agent_command(2, target_system=7)
    tail = ["--abort-action", "hold", "--abort-action", "land", "--stream-rate=10",
            "--velocity-lag", "0.5", "--abort-action", "rtl"]  # fmt: skip
    assert argv[-len(tail) :] == tail  # after every fixed argument: the last one wins
    fixed = argv[: -len(tail)]
    assert fixed[fixed.index("--id") + 1] == "2" and "tcp:127.0.0.1:5770" in fixed
    assert fixed[fixed.index("--target-system") + 1] == "7" and "--zenoh-connect" in fixed
    from agent.cli import build_parser

    parsed = build_parser().parse_args(argv[3:])  # what agent 2 runs with
    assert parsed.abort_action == "rtl" and parsed.velocity_lag == 0.5 and parsed.id == 2
    assert parsed.stream_rate == 10.0


def test_swarm_gcs_run_refuses_a_wiring_agent_arg(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from gcs.cli import main

    path = write(tmp_path, BASE)
    assert main(["run", str(path), "--out", str(tmp_path / "o"), "--agent-arg=--id"]) == 2
    assert "--agent-arg='--id' is refused: the launcher sets --id itself" in capsys.readouterr().err
    bad = write(tmp_path, BASE + "[agent]\nargs = ['--swarm', 'x']\n", "bad.toml")
    assert main(["run", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "bad.toml [agent]" in err and "'args' [0] = '--swarm' is refused" in err
