"""`swarm-gcs`: the ground station's command line.

    swarm-gcs sim SCENARIO.toml [--seed S] [--runs K] [--out DIR] [--jobs J] [--solver NAME]
    swarm-gcs figures DIR
    swarm-gcs packing [--sizes 5 10 20 30 50] [--seeds K] [--out DIR]
    swarm-gcs run SCENARIO.toml [--seed S] [--out DIR] [--speedup K] [--viewer | --connect URL]
                  [--attach CONN ...] [--agent-arg=ARG ...] [--json]

Exit codes: 0 job finished (for `run`: mission complete, the swarm arrived); 2 bad input
(unreadable or invalid scenario, bad flags); `run` only: 3 aborted by the user (Ctrl-C or
SIGTERM), 4 collision (between vehicles or with an obstacle; wins over every other ending),
5 lost vehicle (MAVLink silent or an agent process died), 6 timeout (duration_s reached, or
preflight or the go not done in time), 7 the swarm could not be started (sitl-fleet or the
bus session failed, e.g. no free port).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import tomllib
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tqdm import tqdm

from agent.bus import BusConfigError, add_bus_flags, settings_from_args, wire
from agent.faults import MAX_FAULTS, load_faults
from agent.guidance.params import ConfigError, GuidanceParams, build_dataclass
from agent.scenario import Scenario, load_defaults, load_scenario
from agent.scenario_live import AgentOptions, refused_agent_arg
from gcs.summary import RunSummary, aggregate

if TYPE_CHECKING:
    from gcs.live import JoinSettings

EXIT_OK = 0
EXIT_BAD_INPUT = 2
EXIT_ABORTED = 3
EXIT_COLLISION = 4
EXIT_LOST_VEHICLE = 5
EXIT_TIMEOUT = 6
EXIT_START_FAILED = 7
EXIT_BLOCKED = 8
LIVE_EXIT_CODES = {
    "arrived": EXIT_OK,
    "aborted": EXIT_ABORTED,
    "collision": EXIT_COLLISION,
    "lost_vehicle": EXIT_LOST_VEHICLE,
    "timeout": EXIT_TIMEOUT,
    "failed": EXIT_START_FAILED,
    "blocked": EXIT_BLOCKED,
}


FAULTS_HELP = (
    "a fault schedule ([[faults]] tables, see the README's fault table) injected besides the "
    "scenario's own [[faults]]"
)


def run_name(scenario: Scenario, seed: int) -> str:
    return f"{scenario.name}_seed{seed}"


def _fly_one(job: tuple[Scenario, int, Path | None]) -> RunSummary:
    """One recorded run (top-level so worker processes can run it)."""
    from gcs.record import RunRecorder
    from gcs.sim import simulate

    scenario, seed, out_dir = job
    if out_dir is None:
        return simulate(scenario, seed).summary
    path = out_dir / f"{run_name(scenario, seed)}.rrd"
    with RunRecorder(path, name=run_name(scenario, seed)) as recorder:
        summary = simulate(scenario, seed, recorder).summary
    summary["recording"] = path.name
    return summary


def parameter_overrides(assignments: Sequence[str]) -> dict[str, Any]:
    """`--set key=value` pairs, each value read as a TOML value (numbers, strings, arrays)."""
    table: dict[str, Any] = {}
    for assignment in assignments:
        key, sep, value = assignment.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set expects key=value, got {assignment!r}")
        try:
            table[key.strip()] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            table[key.strip()] = value  # a bare word: take it as a string
    return table


def with_overrides(scenario: Scenario, overrides: dict[str, Any]) -> Scenario:
    """The scenario with [params] keys replaced, validated like the scenario file itself."""
    if not overrides:
        return scenario
    current = {f.name: getattr(scenario.params, f.name) for f in dataclasses.fields(GuidanceParams)}
    params = build_dataclass(GuidanceParams, {**current, **overrides}, "--set")
    return dataclasses.replace(scenario, params=params)


def with_agent_args(scenario: Scenario, extra: Sequence[str]) -> Scenario:
    """The scenario with `--agent-arg` values appended to its `[agent] args`, refused like
    those (the launcher's wiring flags)."""
    for arg in extra:
        why = refused_agent_arg(arg)
        if why is not None:
            raise ConfigError(f"--agent-arg={arg!r} is refused: {why}")
    if not extra:
        return scenario
    agent = AgentOptions(args=(*scenario.agent.args, *extra))
    return dataclasses.replace(scenario, agent=agent)


def with_faults(scenario: Scenario, path: str | None) -> Scenario:
    """The scenario with a `--faults FILE`'s schedule added to its own `[[faults]]`."""
    if path is None:
        return scenario
    extra = load_faults(Path(path), scenario.swarm.n)
    schedule = tuple(sorted((*scenario.faults, *extra), key=lambda f: f.at_s))
    if len(schedule) > MAX_FAULTS:
        raise ConfigError(f"--faults {path}: {len(schedule)} faults in all; at most {MAX_FAULTS}")
    return dataclasses.replace(scenario, faults=schedule)


def cmd_sim(args: argparse.Namespace) -> int:
    overrides = parameter_overrides(args.set)
    if args.solver:
        overrides["solver"] = args.solver
    scenario = with_overrides(load_scenario(Path(args.scenario)), overrides)
    scenario = with_faults(scenario, args.faults)
    if args.vehicle is not None or args.actuation_delay is not None:
        sim = dataclasses.replace(
            scenario.sim,
            vehicle=args.vehicle or scenario.sim.vehicle,
            actuation_delay_s=(
                scenario.sim.actuation_delay_s
                if args.actuation_delay is None
                else args.actuation_delay
            ),
        )
        scenario = dataclasses.replace(scenario, sim=sim)
    if args.runs < 1:
        raise ConfigError("--runs must be at least 1")
    out_dir: Path = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    seeds = [args.seed + k for k in range(args.runs)]
    jobs = [(scenario, seed, None if args.no_record else out_dir) for seed in seeds]
    runs: list[RunSummary] = []
    progress = tqdm(total=len(jobs), desc=scenario.name, unit="run", disable=len(jobs) < 2)
    if args.jobs > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(max_workers=min(args.jobs, len(jobs))) as pool:
            for summary in pool.map(_fly_one, jobs):
                runs.append(summary)
                progress.update()
    else:
        for job in jobs:
            runs.append(_fly_one(job))
            progress.update()
    progress.close()
    for summary in runs:
        summary["real_time_factor"] = summary["sim_time_s"] / max(summary["wall_time_s"], 1e-9)
    result: dict[str, Any] = {"runs": runs, "aggregate": aggregate(runs)}
    summary_path = out_dir / "summary.json"
    summary_path.write_text(json.dumps(result, indent=2) + "\n")
    agg = result["aggregate"]
    print(
        f"{scenario.name}: {agg['arrived']}/{agg['runs']} arrived, "
        f"collisions uav={agg['collisions_uav']} obstacle={agg['collisions_obstacle']}, "
        f"d_mean_final median={_fmt(agg['d_mean_final_m']['median'])} m, "
        f"MPC solve p99={_fmt(agg['mpc_solve_ms']['p99'])} ms"
    )
    print(f"summary: {summary_path}")
    if not args.no_record:
        first = out_dir / f"{run_name(scenario, seeds[0])}.rrd"
        print(f"recordings: {out_dir}/*.rrd  (replay one with: rerun {first})")
    return EXIT_OK


def _fmt(value: float | None, unit: str = "") -> str:
    return "n/a" if value is None else f"{value:.2f}{unit}"


def cmd_figures(args: argparse.Namespace) -> int:
    from gcs.figures import write_figures

    run_dir = Path(args.dir)
    if not run_dir.is_dir():
        raise ConfigError(f"{run_dir} is not a directory")
    written = write_figures(run_dir)
    if not written:
        raise ConfigError(f"no run recordings or packing results found in {run_dir}")
    for path in written:
        print(path)
    return EXIT_OK


def cmd_packing(args: argparse.Namespace) -> int:
    from gcs.packing import packing_experiment

    if args.scenario:
        base = load_scenario(Path(args.scenario))
        params, vehicle = base.params, base.vehicle
    else:
        params, vehicle = load_defaults()
    sizes = sorted(set(args.sizes))
    if not sizes or min(sizes) < 3:
        raise ConfigError("--sizes must list swarm sizes of at least 3")
    result = packing_experiment(sizes, list(range(args.seeds)), params, vehicle)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "packing.json"
    path.write_text(json.dumps(result, indent=2) + "\n")
    for row in result["results"]:
        print(f"N={row['n']:3d}  density min={row['density_min']:.3f} max={row['density_max']:.3f}")
    print(f"packing results: {path}")
    return EXIT_OK


def cmd_certs(args: argparse.Namespace) -> int:
    from agent.bus.access import GCS_MEMBER, ROUTER_MEMBER, agent_member
    from gcs.certs import make_swarm_certificates, make_vehicle_keys

    if not 0 <= args.agents <= wire.MAX_AGENT_ID:
        raise ConfigError(f"--agents must lie within [0, {wire.MAX_AGENT_ID}], got {args.agents}")
    members = [GCS_MEMBER, *(agent_member(k) for k in range(1, args.agents + 1)), *args.member]
    if args.router:
        members.append(ROUTER_MEMBER)
    try:
        configs = make_swarm_certificates(
            Path(args.out_dir), members, valid_days=args.days, hosts=args.hosts,
            overwrite=args.overwrite, verify_name_on_connect=not args.no_verify_name,
            access_control=not args.no_access_control,
        )  # fmt: skip
        keys = (
            make_vehicle_keys(Path(args.out_dir), args.agents, overwrite=args.overwrite)
            if args.mavlink_keys and args.agents
            else {}
        )
    except ValueError as err:
        raise ConfigError(str(err)) from None
    for name, config in configs.items():
        print(f"{name}: {config}")
    for k, key in keys.items():
        print(f"vehicle {k} MAVLink signing key: {key}")
    out = Path(args.out_dir).resolve()
    print(
        f"swarm CA: {out / 'ca.pem'} (keep {out / 'ca-key.pem'} off the vehicles)\n"
        "each member: --zenoh-config <its .json5> with tls/HOST:PORT endpoints, e.g. "
        "swarm-agent --id 1 ... --zenoh-config agent-1.json5 --zenoh-listen tls/0.0.0.0:7447"
        + (
            "; through the router: swarm-gcs router --zenoh-config router.json5 --zenoh-listen "
            "tls/0.0.0.0:7447, members with --zenoh-mode client --zenoh-connect tls/ROUTER:7447"
            if args.router else ""
        )
    )  # fmt: skip
    return EXIT_OK


def cmd_router(args: argparse.Namespace) -> int:
    import signal
    import threading

    from gcs.router import serve

    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise ConfigError("--duration must be a positive number of seconds")
    try:
        settings = settings_from_args(args)
    except BusConfigError as exc:
        raise ConfigError(str(exc)) from None
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    if args.duration is not None:
        threading.Timer(args.duration, stop.set).start()

    def opened(session: Any) -> None:
        where = ", ".join(settings.listen) or f"the endpoints of {settings.config_file}"
        print(f"router {session.zid()} routing the swarm's bus on {where}", flush=True)

    try:
        serve(settings, stop, opened)
    except BusConfigError as exc:
        raise ConfigError(str(exc)) from None
    print("router stopped", flush=True)
    return EXIT_OK


def cmd_run(args: argparse.Namespace) -> int:
    from gcs.live import run_live
    from gcs.live.nethook import parse_hook
    from gcs.record import SinkFactory, check_viewer_url, viewer_sinks

    scenario = with_agent_args(load_scenario(Path(args.scenario)), args.agent_arg)
    scenario = with_overrides(with_faults(scenario, args.faults), parameter_overrides(args.set))
    if not (math.isfinite(args.speedup) and args.speedup > 0.0):
        raise ConfigError("--speedup must be a positive number")
    n = scenario.swarm.n
    if n > wire.MAX_AGENT_ID:
        raise ConfigError(
            f"{args.scenario}: n = {n}, but a live swarm has at most {wire.MAX_AGENT_ID} "
            f"vehicles (agent ids 1..{wire.MAX_AGENT_ID} on the bus)"
        )
    attach: list[str] = [conn.strip() for conn in args.attach or []]
    if args.attach is not None and len(attach) != n:
        raise ConfigError(
            f"--attach gives {len(attach)} connection(s), but {args.scenario} has n = {n}: "
            "give one per vehicle (vehicle k = the k-th)"
        )
    if any(not conn for conn in attach):
        raise ConfigError("--attach: an empty connection")
    if not (math.isfinite(args.preflight_timeout) and args.preflight_timeout > 0.0):
        raise ConfigError("--preflight-timeout must be a positive number of seconds")
    if args.mavlink_keys is not None and args.attach is None:
        raise ConfigError(
            "--mavlink-keys is for --attach: the fleet the GCS starts gets fresh keys"
        )
    if args.mavlink_keys is not None and not Path(args.mavlink_keys).is_dir():
        raise ConfigError(f"--mavlink-keys {args.mavlink_keys}: no such directory")
    join = _join_settings(args)
    sinks: SinkFactory | None = None
    if args.connect is not None:
        try:
            sinks = viewer_sinks(connect_url=check_viewer_url(args.connect))
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
    elif args.viewer:
        sinks = viewer_sinks(spawn=True)
    out_dir = Path(args.out)
    summary_path = out_dir / "summary.json"
    # With --json stdout carries only the summary; the live status goes to stderr.
    status = sys.stderr if args.json else sys.stdout

    def write(summary: RunSummary) -> None:
        result = {"runs": [summary], "aggregate": aggregate([summary])}
        summary_path.write_text(json.dumps(result, indent=2) + "\n")
        if args.json:
            print(json.dumps(result, indent=2))

    hook = parse_hook(args.network_hook) if args.network_hook is not None else []
    summary = run_live(
        scenario, args.seed, out_dir, args.speedup,
        status_out=status, attach=attach, autopilot=args.autopilot, extra_sinks=sinks,
        finish=write, join=join, preflight_timeout_s=args.preflight_timeout,
        mavlink_signing=not args.no_mavlink_signing,
        mavlink_keys=Path(args.mavlink_keys) if args.mavlink_keys else None,
        network_hook=hook,
    )  # fmt: skip
    code = LIVE_EXIT_CODES[summary["outcome"]]
    recording = out_dir / "run.rrd"
    print(
        f"summary: {summary_path}; recording: {recording} (replay: rerun {recording})", file=status
    )
    when = f" at t={summary['sim_time_s']:.1f} s" if summary["sim_time_s"] else ""
    print(
        f"{scenario.name}: MISSION {summary['outcome'].upper().replace('_', ' ')}{when}: "
        f"{summary['reason']}; collisions uav={summary['collisions_uav']} "
        f"obstacle={summary['collisions_obstacle']}, "
        f"min separation {_fmt(summary['min_separation_m'], ' m')}; exit code {code}",
        file=status,
    )
    return code


def _join_settings(args: argparse.Namespace) -> JoinSettings | None:
    """--join and the GCS's own bus flags; ConfigError where they are refused."""
    from gcs.live import JoinSettings

    bus_flags = [
        flag for flag, value in (
            ("--zenoh-mode", args.zenoh_mode), ("--zenoh-listen", args.zenoh_listen),
            ("--zenoh-connect", args.zenoh_connect), ("--zenoh-config", args.zenoh_config),
        ) if value is not None
    ]  # fmt: skip
    if args.join is None:
        if bus_flags:
            raise ConfigError(
                f"{', '.join(bus_flags)} only with --join: the swarm the GCS starts itself "
                "talks over loopback endpoints of its own"
            )
        return None
    if args.attach is not None or args.agent_arg:
        raise ConfigError(
            "--join starts no process: --attach and --agent-arg belong to the agents on "
            "the vehicles (give them on their own command lines)"
        )
    if not (args.zenoh_connect or args.zenoh_listen or args.zenoh_config):
        raise ConfigError(
            "--join needs a way onto the swarm's bus: --zenoh-connect ENDPOINT (an agent or "
            "the router), --zenoh-listen ENDPOINT, or --zenoh-config FILE"
        )
    try:
        wire.check_swarm_name(args.join)
        return JoinSettings(args.join, settings_from_args(args))
    except (ValueError, BusConfigError) as exc:
        raise ConfigError(f"--join: {exc}") from None


def _add_set_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a guidance parameter, e.g. --set k_target=0.25 (repeatable)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="swarm-gcs", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    sim = sub.add_parser("sim", help="fly a scenario in the in-process simulator")
    sim.add_argument("scenario", help="scenario TOML file (see configs/scenarios/)")
    sim.add_argument("--seed", type=int, default=0, help="seed of the first run (default 0)")
    sim.add_argument("--runs", type=int, default=1, help="runs with seeds S, S+1, ... (default 1)")
    sim.add_argument("--out", default="runs/sim", help="output directory (default runs/sim)")
    sim.add_argument("--jobs", type=int, default=1, help="runs flown in parallel (default 1)")
    sim.add_argument(
        "--solver", choices=["osqp", "daqp", "daqp-miqp"], help="override the QP solver"
    )
    sim.add_argument("--no-record", action="store_true", help="skip the rerun recordings")
    sim.add_argument("--faults", metavar="FILE", help=FAULTS_HELP)
    sim.add_argument(
        "--vehicle", choices=["ideal", "sitl"], default=None,
        help="ideal: eq. 1 flies the guidance inputs (the paper, default); sitl: the built-in "
        "SITL's ArduCopter (stock parameters) follows velocity setpoints, as in a live run, "
        "and every agent flies its MPC by the vehicle's parameters, as swarm-agent does",
    )  # fmt: skip
    sim.add_argument(
        "--actuation-delay", type=float, default=None, metavar="S",
        help="with --vehicle sitl: seconds from a state measured to its setpoint acting (a "
        "live run's tick latency times its speed-up)",
    )  # fmt: skip
    _add_set_flag(sim)
    sim.set_defaults(handler=cmd_sim)

    figures = sub.add_parser("figures", help="draw the paper's figures from a run directory")
    figures.add_argument("dir", help="directory holding *.rrd, summary.json, packing.json")
    figures.set_defaults(handler=cmd_figures)

    packing = sub.add_parser("packing", help="packing-density experiment (Figure 30)")
    packing.add_argument("--sizes", type=int, nargs="+", default=[5, 10, 20, 30, 40, 50])
    packing.add_argument("--seeds", type=int, default=1, help="seeds per size (default 1)")
    packing.add_argument(
        "--scenario", help="take parameters from this scenario instead of defaults"
    )
    packing.add_argument("--out", default="runs/packing", help="output directory")
    packing.set_defaults(handler=cmd_packing)

    certs = sub.add_parser(
        "certs", help="a swarm CA and per-member certificates for mutual TLS on the bus"
    )
    certs.add_argument("out_dir", metavar="DIR", help="directory to write them into")
    certs.add_argument(
        "--agents", type=int, default=0, metavar="N", help="members agent-1 .. agent-N"
    )
    certs.add_argument(
        "--member", action="append", default=[], metavar="NAME",
        help="a further member (repeatable); gcs is always one",
    )  # fmt: skip
    certs.add_argument(
        "--hosts", nargs="+", default=["localhost", "127.0.0.1"], metavar="HOST",
        help="names and addresses members are reached at (subject alternative names)",
    )  # fmt: skip
    certs.add_argument(
        "--router", action="store_true",
        help="also a member 'router' for swarm-gcs router (its clients take every member's "
        "puts from it; it checks each against the client's certificate)",
    )  # fmt: skip
    certs.add_argument(
        "--mavlink-keys", action="store_true",
        help="also DIR/vehicle-K.key for K = 1..N (--agents): each vehicle's MAVLink 2 signing "
        "key, shared by its autopilot and its agent (swarm-agent --signing-key)",
    )  # fmt: skip
    certs.add_argument("--days", type=int, default=365, help="validity (default 365)")
    certs.add_argument("--overwrite", action="store_true", help="replace an existing CA")
    certs.add_argument(
        "--no-verify-name", action="store_true",
        help="do not check that a listener's certificate names the address dialled (for "
        "addresses not known in advance; the CA signature still keeps outsiders off)",
    )  # fmt: skip
    certs.add_argument(
        "--no-access-control", action="store_true",
        help="leave out the access control (by default gcs alone may publish mission and "
        "commands, agent-K only agent K's state and diagnostics)",
    )  # fmt: skip
    certs.set_defaults(handler=cmd_certs)

    router = sub.add_parser(
        "router", help="a Zenoh router for the swarm's bus (members join as its clients)"
    )
    add_bus_flags(router, with_mode=False)
    router.add_argument(
        "--duration", type=float, default=None, metavar="S",
        help="stop after S seconds (default: run until Ctrl-C or SIGTERM)",
    )  # fmt: skip
    router.set_defaults(handler=cmd_router)

    run = sub.add_parser("run", help="fly a scenario live: sitl-fleet + swarm-agent processes")
    run.add_argument("scenario", help="scenario TOML file (see configs/scenarios/)")
    run.add_argument("--seed", type=int, default=0, help="seed of the start positions (default 0)")
    run.add_argument("--out", default="runs/live", help="output directory (default runs/live)")
    run.add_argument(
        "--speedup", type=float, default=1.0, help="SITL time speed-up factor (default 1)"
    )
    viewer = run.add_mutually_exclusive_group()
    viewer.add_argument(
        "--viewer", action="store_true", help="also show the run live in a spawned rerun viewer"
    )
    viewer.add_argument(
        "--connect",
        metavar="URL",
        help="also stream the run to a running rerun viewer, e.g. "
        "rerun+http://127.0.0.1:9876/proxy",
    )
    run.add_argument(
        "--autopilot", choices=["ardupilot", "px4"], default="ardupilot",
        help="personality of the built-in SITL's vehicles (ArduPilot Copter or PX4)",
    )  # fmt: skip
    run.add_argument(
        "--attach",
        nargs="+",
        metavar="CONN",
        help="fly these vehicles instead of starting sitl-fleet: one MAVLink connection per "
        "vehicle (vehicle k = the k-th, e.g. tcp:127.0.0.1:5760 for ArduPilot SITL instance 0, "
        "udpout:127.0.0.1:5760 for a sitl-fleet vehicle); the GCS watches udpout: ones over "
        "its own link, others through their agent's state on the bus",
    )
    run.add_argument(
        "--agent-arg", action="append", default=[], metavar="ARG",
        help="an extra swarm-agent argument for every agent, after the scenario's [agent] "
        "args (repeatable; write options as --agent-arg=--abort-action --agent-arg=land); "
        "the launcher's own --id, --mavlink, --swarm, --target-system, --mission and "
        "--zenoh-* are refused",
    )  # fmt: skip
    run.add_argument(
        "--join", metavar="SWARM",
        help="start no process: join the swarm of agents already running on their vehicles "
        "under this swarm name (their --swarm), over the bus as the --zenoh-* flags say, and "
        "fly the scenario's mission with them",
    )  # fmt: skip
    add_bus_flags(run)
    signing = run.add_mutually_exclusive_group()
    signing.add_argument(
        "--no-mavlink-signing", action="store_true",
        help="leave the links to the fleet it starts unsigned (by default each vehicle and its "
        "agent share a fresh MAVLink 2 signing key)",
    )  # fmt: skip
    signing.add_argument(
        "--mavlink-keys", metavar="DIR",
        help="with --attach: the vehicles' signing keys, DIR/vehicle-K.key (swarm-gcs certs "
        "--mavlink-keys); without it attached links are unsigned",
    )  # fmt: skip
    run.add_argument(
        "--preflight-timeout", type=float, default=120.0, metavar="S",
        help="wall seconds for every vehicle to be heard and every agent ready (default 120)",
    )  # fmt: skip
    run.add_argument("--json", action="store_true", help="also print the summary on stdout")
    run.add_argument("--faults", metavar="FILE", help=FAULTS_HELP)
    run.add_argument(
        "--network-hook", metavar="CMD",
        help="the command that injects the bus faults of the schedule (cut_bus, impair_bus, "
        "partition_bus) on the network it owns: run as CMD begin|end FAULT_JSON at each one's "
        "begin and end (see the README's fault table; the network lab's is "
        "tests.support.labfaults)",
    )  # fmt: skip
    _add_set_flag(run)
    run.set_defaults(handler=cmd_run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        code: int = args.handler(args)
    except ConfigError as err:
        print(f"swarm-gcs: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("swarm-gcs: interrupted", file=sys.stderr)
        return 130
    return code


if __name__ == "__main__":
    sys.exit(main())
