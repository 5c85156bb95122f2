"""`sitl-fleet` argument handling, without starting the fleet."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from agent import frames
from sitl import cli
from sitl.autopilot import Px4Vehicle
from sitl.fleet import FleetConfig, FleetCore


def _config(*args: str) -> FleetConfig:
    return cli.config_from_args(cli.build_parser().parse_args(list(args)))


def test_defaults_and_grid_layout() -> None:
    config = _config("--n", "4", "--spacing", "20", "--home", "45,7,300")
    assert [v.system_id for v in config.vehicles] == [1, 2, 3, 4]
    assert (config.base_port, config.speedup, config.host) == (5760, 1.0, "127.0.0.1")
    assert [config.port_of(i) for i in range(4)] == [5760, 5770, 5780, 5790]
    origin = frames.GeoPoint(45.0, 7.0, 300.0)
    offsets = [frames.geodetic_to_enu(v.home, origin) for v in config.vehicles]
    assert offsets == [
        pytest.approx(p, abs=1e-6) for p in ((0, 0, 0), (20, 0, 0), (0, 20, 0), (20, 20, 0))
    ]
    assert all(v.yaw == pytest.approx(math.pi / 2) for v in config.vehicles)  # facing north


def test_first_id_numbers_the_vehicles_from_it() -> None:
    # One vehicle per host, as in the network lab: vehicle 7 is system 7 on its own.
    assert [v.system_id for v in _config("--first-id", "7").vehicles] == [7]
    last = _config("--first-id", "248", "--n", "3").vehicles
    assert [v.system_id for v in last] == [248, 249, 250]


def test_positions_file(tmp_path: Path) -> None:
    path = tmp_path / "pos.csv"
    path.write_text("# east, north\n0,0\n10.5, -3\n\n-7 8  # third\n")
    config = _config("--n", "3", "--positions", str(path))
    origin = cli.DEFAULT_HOME
    got = [frames.geodetic_to_enu(v.home, origin)[:2] for v in config.vehicles]
    assert got == [pytest.approx(p, abs=1e-6) for p in ((0, 0), (10.5, -3), (-7, 8))]
    with pytest.raises(cli.CliError, match="has 3 positions for --n 4"):
        _config("--n", "4", "--positions", str(path))
    path.write_text("1,x\n")
    with pytest.raises(cli.CliError, match=r"pos.csv:1"):
        _config("--n", "1", "--positions", str(path))


def test_seed_randomises_yaw_reproducibly() -> None:
    a = _config("--n", "3", "--seed", "4")
    b = _config("--n", "3", "--seed", "4")
    assert [v.yaw for v in a.vehicles] == [v.yaw for v in b.vehicles]
    assert len({v.yaw for v in a.vehicles}) == 3


def test_outs_and_signing() -> None:
    config = _config(
        "--out", "udp:127.0.0.1:14550", "--out", "127.0.0.2:14551", "--signing-key", "k"
    )
    assert config.outs == (("127.0.0.1", 14550), ("127.0.0.2", 14551))
    assert config.signing is not None and len(config.signing.secret_key) == 32
    hex_key = "ab" * 32
    signing = _config("--signing-key", hex_key).signing
    assert signing is not None and signing.secret_key == bytes.fromhex(hex_key)


def test_autopilot_personality() -> None:
    assert _config().autopilot == "ardupilot"
    config = _config("--autopilot", "px4")
    assert config.autopilot == "px4"
    assert all(isinstance(v, Px4Vehicle) for v in FleetCore(config).vehicles)
    with pytest.raises(SystemExit):  # argparse: not one of the choices
        _config("--autopilot", "inav")
    with pytest.raises(ValueError, match="autopilot must be one of"):
        FleetConfig(vehicles=config.vehicles, autopilot="inav")


@pytest.mark.parametrize(
    "args",
    [
        ["--n", "251"],
        ["--spacing", "-1"],
        ["--speedup", "inf"],
        ["--base-port", "65535", "--n", "2"],
        ["--out", "udp:host:0"],
        ["--physics-hz", "0"],
        ["--first-id", "0"],
        ["--first-id", "249", "--n", "3"],
    ],
)
def test_bad_values_are_refused(args: list[str]) -> None:
    with pytest.raises(cli.CliError):
        _config(*args)
