"""``ddmr-hil``: the command line of the co-simulation stack.

Errors a user can act on (a bad scenario, an unknown controller or bus, a
broken log) are ``ddmr_errors.UserError``: printed as one line naming the
file, key and value, with the error's exit status (2 for bad input); a run
that fails (controller died or hung, bus lost) exits with status 1 after
closing its log and writing its report. Anything else is a bug and keeps its
traceback.
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
from pathlib import Path
from typing import Callable

from ddmr_errors import EXIT_RUN_FAILED, UserError
from hil import GCS_DEFAULT, STANDALONE_BUS

# commands that live in their own module, by name: only the one asked for is imported (the whole
# set costs ~0.4 s of imports, paid by every `ddmr-hil run` and controller process before this)
COMMAND_MODULES = {"replay": "hil.replay", "paper": "hil.paper", "sweep": "hil.sweep", "tune": "hil.tune",
                   "schema": "hil.schema_doc"}
DEFAULT_SCENARIO = "circle.toml"  # of the scenarios shipped with the package (hil.resources)

BUS_HELP = ("CAN bus: socket:PATH|NAME (default; the project's own Unix-socket bus, a fresh channel per run), "
            "socketcan:vcan0, remote:ws://127.0.0.1:54701, udp_multicast:239.74.163.2, virtual:NAME, or "
            "INTERFACE:CHANNEL[?KEY=VALUE&...] for any python-can interface (pcan:PCAN_USBBUS1?bitrate=500000)")
BUS_OPTION_HELP = "KEY=VALUE keyword argument of the bus interface, e.g. bitrate=500000 (repeatable)"


def _parser(command: str | None = None) -> argparse.ArgumentParser:
    """The command line; ``command``: the one about to run (its module alone is imported when it
    is one of COMMAND_MODULES, none when it is built in), or None for all (help, a bad command)."""
    ap = argparse.ArgumentParser(prog="ddmr-hil", description="Co-simulation and HIL stack for differential-drive robots.")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    run = sub.add_parser("run", help="run a scenario: plant FMU here, controller as its own process",
                         description="Run a scenario file end to end and record it to OUT/run.mcap.")
    run.add_argument("scenario", help="scenario TOML file (see scenarios/)")
    run.add_argument("--controller", help="controller to use instead of the scenario's (fo-sta-ac, sta-ac, smc-ac, pi)")
    run.add_argument("--bus", help=BUS_HELP)
    run.add_argument("--bus-option", action="append", metavar="KEY=VALUE", help=BUS_OPTION_HELP)
    run.add_argument("--mode", choices=("lockstep", "realtime"), help="lockstep (deterministic, as fast as possible) "
                     "or realtime (paced to the wall clock times the scenario's speed)")
    run.add_argument("--duration", type=float, help="override the scenario's duration (s of sim time)")
    run.add_argument("--out", default=None, help="output folder (default out/<scenario name>)")
    run.add_argument("--in-process", action="store_true", help="call the controller in this process (sweeps, comparison)")
    run.add_argument("--gcs", default=GCS_DEFAULT, help=f"ground-station MAVLink link of the controller "
                     f"(default {GCS_DEFAULT}, where QGroundControl and MAVProxy listen), or none")
    run.add_argument("--no-report", action="store_true", help="do not write report.html next to the log")
    run.add_argument("--foxglove", nargs="?", const="", metavar="[HOST:]PORT", help="serve the run live to "
                     "Foxglove (WebSocket, the log's topics) on 127.0.0.1:8765, or the given port / host:port")

    ctl = sub.add_parser("controller", help="the controller process alone (for a real robot or another sim)",
                         description="Answer every Sync on the bus with a TorqueCommand; MAVLink ground rover toward ground stations.")
    ctl.add_argument("--scenario", help="file whose [controller], [trajectory] and control period to use "
                     "(default: the shipped circle scenario)")
    ctl.add_argument("--controller", help="controller name instead of the scenario's")
    ctl.add_argument("--bus", default=STANDALONE_BUS, help=BUS_HELP + f" (default {STANDALONE_BUS})")
    ctl.add_argument("--bus-option", action="append", metavar="KEY=VALUE", help=BUS_OPTION_HELP)
    ctl.add_argument("--pose", default="udpin:127.0.0.1:14560", help="MAVLink link the pose (ODOMETRY) arrives on")
    ctl.add_argument("--gcs", default=GCS_DEFAULT, help=f"ground-station link (default {GCS_DEFAULT}), or none")
    ctl.add_argument("--arm", action="store_true", help="start armed (else a ground station must arm it)")
    ctl.add_argument("--sysid", type=int, default=1, help="MAVLink system id (default 1)")
    ctl.add_argument("--gcs-allow-remote", action="store_true", help="allow a ground-station address off this machine "
                     "(the default link is loopback only)")
    ctl.add_argument("--mavlink-key", metavar="HEX|FILE", help="MAVLink 2 signing on the ground-station link: a "
                     "32-byte key as 64 hex digits, or a file holding them; unsigned commands are then refused")
    ctl.add_argument("--telemetry-fd", type=int, default=None, help=argparse.SUPPRESS)

    plant = sub.add_parser("plant", help="the sim side alone, for a controller written elsewhere",
                           description="Step the plant FMU in lockstep with an external controller on the bus.")
    plant.add_argument("scenario")
    plant.add_argument("--bus", default=STANDALONE_BUS, help=BUS_HELP + f" (default {STANDALONE_BUS})")
    plant.add_argument("--bus-option", action="append", metavar="KEY=VALUE", help=BUS_OPTION_HELP)
    plant.add_argument("--pose", default="udpout:127.0.0.1:14560", help="where to send the pose (ODOMETRY)")
    plant.add_argument("--mode", choices=("lockstep", "realtime"))
    plant.add_argument("--out", default=None, help="output folder for run.mcap")

    fmu = sub.add_parser("fmu", help="the plant FMU")
    fsub = fmu.add_subparsers(dest="fmu_command", required=True, metavar="ACTION")
    fb = fsub.add_parser("build", help="write a self-contained FMU (binary + sources) for any FMI tool")
    fb.add_argument("-o", "--output", default="DDMR.fmu", help="output path (default DDMR.fmu)")
    fb.add_argument("--fmi-version", type=int, choices=(2, 3), default=2)

    demo = sub.add_parser("demo", help="one circle run over the full stack, with its report (a quick look)")
    demo.add_argument("--out", default="out", help="output folder (default out)")

    rep = sub.add_parser("report", help="metrics.json and report.html of one or more runs")
    rep.add_argument("runs", nargs="+", help="run.mcap files")
    rep.add_argument("-o", "--out", default="report", help="output folder (default report)")
    rep.add_argument("--transient", type=float, default=10.0, help="seconds left out of steady-state figures")

    exp = sub.add_parser("export", help="a run's CAN frames as a python-can capture, or its time series for pandas",
                         description="RUN.mcap -o capture.blf|.asc|.log|.csv|.trc: every CAN frame through python-can's "
                         "writer; -o series.csv|.parquet --topics ...: the decoded topics as one table (see logs/export.py)")
    exp.add_argument("run", help="run.mcap")
    exp.add_argument("-o", "--output", required=True, help="output file; its suffix chooses the format")
    exp.add_argument("--topics", help="comma-separated topics for a time series (default with .parquet: "
                     "/plant/state,/controller/state); with .csv it makes a time series instead of a CAN capture")

    # Commands that live in their own module: each has add_parser(subparsers) and
    # run(args) -> exit status (set as the parser's handler).
    builtin = set(sub.choices)
    for name, module in COMMAND_MODULES.items():
        if command in builtin or (command in COMMAND_MODULES and command != name):
            continue
        if importlib.util.find_spec(module) is not None:
            importlib.import_module(module).add_parser(sub)
    return ap


def _command_of(argv: list[str]) -> str | None:
    """The command word, when it is argv's first word (as argparse requires before the command's own)."""
    return argv[0] if argv and not argv[0].startswith("-") else None


_SIGNAL_SEEN: list[int] = []  # the signal that interrupted this process's run, for its exit status


def _sigterm_as_interrupt() -> None:
    """SIGTERM ends a run as Ctrl-C does: the log is closed, not cut.

    The handler runs between Python bytecodes, so also right after a call into
    the FMU returns: each doStep's cost is bounded (plant.h_max, the FMU's
    MAX_SUB_STEPS), so a signal ends a run within a step, not after minutes.
    """
    import signal

    def handler(signum, frame):
        _SIGNAL_SEEN.append(signum)
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def _interrupted(res) -> int:
    """One line for a run ended by a signal (its log closed), and 128 + the signal as exit status."""
    import signal

    signum = res.signum or (_SIGNAL_SEEN[0] if _SIGNAL_SEEN else signal.SIGINT)
    print(f"ddmr-hil: interrupted by {signal.Signals(signum).name} at sim time {res.sim_time:.3f} s; "
          f"the log is closed: {res.mcap_path}", file=sys.stderr)
    return 128 + signum


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = _parser(_command_of(argv)).parse_args(argv)
    if args.command in ("run", "plant", "demo"):
        _sigterm_as_interrupt()
    try:
        return _dispatch(args)
    except KeyboardInterrupt:
        print("ddmr-hil: interrupted", file=sys.stderr)
        return 128 + (_SIGNAL_SEEN[0] if _SIGNAL_SEEN else 2)
    except UserError as e:  # the one marker of an error the user can act on; anything else is a bug
        print(f"ddmr-hil: error: {e}", file=sys.stderr)
        return e.exit_status


def _dispatch(args) -> int:
    if getattr(args, "bus_option", None):  # --bus-option folds into the spec: one string reaches every process
        from hil.canbus.spec import BusSpecError, with_options

        if not args.bus:
            raise BusSpecError("--bus-option needs --bus (the options belong to that interface)")
        args.bus = with_options(args.bus, args.bus_option)
    if getattr(args, "handler", None) is not None:
        return args.handler(args)
    if args.command == "fmu":
        from plant_fmu.build import build_fmu

        out = build_fmu(Path(args.output), fmi_version=args.fmi_version)
        print(f"wrote {out}")
        return 0
    if args.command == "controller":
        from hil.controller_process import run_controller
        from hil.scenario import load_scenario

        _check_link("--gcs", args.gcs, args.gcs_allow_remote, "--gcs-allow-remote")
        _check_link("--pose", args.pose)
        sc = load_scenario(args.scenario or _shipped_scenario())
        if args.controller:
            sc = sc.with_overrides(controller=args.controller)
        return run_controller(scenario=sc, bus_spec=args.bus, pose_url=args.pose, gcs_url=args.gcs,
                              armed=args.arm, telemetry_fd=args.telemetry_fd, sysid=args.sysid,
                              gcs_allow_remote=args.gcs_allow_remote, signing_key=_signing_key(args.mavlink_key))
    if args.command == "export":
        from logs import export
        from logs.reader import load_run

        run, out = load_run(args.run), Path(args.output)
        topics = [t.strip() for t in args.topics.split(",") if t.strip()] if args.topics else None
        if topics or out.suffix.lower() == ".parquet":
            print(f"wrote {out}: {export.export_series(run, out, topics)} rows")
        else:
            print(f"wrote {out}: {export.export_can(run, out)} CAN frames")
        return 0
    if args.command == "report":
        from hil.outdir import make_out_dir
        from logs.report import write_report

        path = write_report([Path(r) for r in args.runs], make_out_dir(args.out, "-o"), transient_s=args.transient)
        print(f"report: {path}")
        return 0
    if args.command in ("run", "demo"):
        if args.command == "run":
            _check_link("--gcs", args.gcs)
        return _run(args)
    if args.command == "plant":
        _check_link("--pose", args.pose)
        return _plant(args)
    raise AssertionError(args.command)


def _shipped_scenario() -> Path:
    from hil.resources import packaged

    return packaged("scenarios", DEFAULT_SCENARIO)


class MavlinkOptionError(UserError, ValueError):
    """A MAVLink option a user can fix: a link address or a signing key."""


def _check_link(option: str, url: str | None, allow_remote: bool = False, remote_flag: str | None = None) -> None:
    from hil.mavlink import check_url

    if url and url != "none":
        try:
            check_url(url, allow_remote=allow_remote)
        except ValueError as e:
            hint = f" (on the command line: {remote_flag})" if remote_flag else " (loopback only)"
            raise MavlinkOptionError(f"{option} {url}: {e}{hint}") from None


def _signing_key(spec: str | None) -> bytes | None:
    if spec is None:
        return None
    text = Path(spec).read_text().strip() if Path(spec).is_file() else spec.strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != 32:
        raise MavlinkOptionError(f"--mavlink-key: {spec!r} is not 32 bytes as 64 hex digits (nor a file holding them)")
    return key


def _plant(args) -> int:
    from hil.runner import START_TIMEOUT_S, run_scenario
    from hil.scenario import ScenarioError, load_scenario

    sc = load_scenario(args.scenario).with_overrides(bus=args.bus, mode=args.mode)
    if sc.bus == "socket:":
        raise ScenarioError(sc.path, "run.bus", sc.bus, "ddmr-hil plant needs a named bus (give --bus, e.g. "
                            "socket:robot0): the controller must be told the same bus")
    out = Path(args.out) if args.out else Path("out") / f"{sc.name}-plant"
    print(f"plant on {sc.bus}, pose to {args.pose}: waiting up to {START_TIMEOUT_S:g} s for a controller's first "
          f"TorqueCommand (step 0 is sent again until one answers), then up to {sc.answer_timeout:g} s per step",
          file=sys.stderr)
    res = run_scenario(sc, out_dir=out, external_pose_url=args.pose, progress=True)
    print(f"{res.steps} steps, {res.sim_time:.2f} s of sim time in {res.wall_time:.2f} s")
    print(f"log: {res.mcap_path}")
    if res.exit_reason == "interrupted":
        return _interrupted(res)
    if not res.ok:
        print(f"ddmr-hil: run failed: {res.error}", file=sys.stderr)
        return EXIT_RUN_FAILED
    if res.exit_reason != "completed":  # e.g. completed_with_faults: stalls or bus faults, in /events
        print(f"ddmr-hil: warning: run {res.exit_reason.replace('_', ' ')}: see /events in {res.mcap_path}",
              file=sys.stderr)
    return 0


def _foxglove_live(spec: str | None):
    """The live Foxglove server --foxglove asks for (None without it); its address on stderr."""
    if spec is None:
        return None
    from hil.foxglove_live import FoxgloveLive, parse_address

    host, port = parse_address(spec)
    live = FoxgloveLive(host, port)
    print(f"foxglove: live on {live.url()} (Foxglove: Open connection -> Foxglove WebSocket)", file=sys.stderr)
    return live


def _run(args) -> int:
    from hil.scenario import load_scenario

    if getattr(args, "foxglove", None) is not None:  # a bad address is said before anything starts
        from hil.foxglove_live import parse_address

        parse_address(args.foxglove)
    if args.command == "demo":
        sc = load_scenario(_shipped_scenario())
        out = Path(args.out) / sc.name
        gcs, in_process, report = GCS_DEFAULT, False, True
    else:
        sc = load_scenario(args.scenario).with_overrides(controller=args.controller, bus=args.bus, mode=args.mode,
                                                          duration=args.duration)
        out = Path(args.out) if args.out else Path("out") / sc.name
        gcs, in_process, report = args.gcs, args.in_process, not args.no_report
        if in_process and sc.mode == "realtime":
            from hil.scenario import ScenarioError

            # called in-process, the controller answers at once: there is nothing to pace, and the
            # log would say realtime of a lockstep run
            raise ScenarioError(sc.path, "run.mode", sc.mode, "--in-process runs lockstep only; drop "
                                "--in-process to run in real time with the controller as its own process")
    print(f"running {sc.path}: {sc.controller_name} on "
          f"{'the controller called in-process' if in_process else sc.bus}, {sc.duration:g} s at "
          f"{1 / sc.control_period:g} Hz, {sc.mode}", file=sys.stderr)
    early = None
    if not in_process:
        from hil.controller_launch import EarlyController

        # the controller process starts now: its start-up overlaps the runner's imports below
        try:
            early = EarlyController(sc, out, gcs)
        except Exception:  # a bus that does not open, a locked folder: the run below says so, with its log
            early = None
    live = None
    try:
        live = _foxglove_live(getattr(args, "foxglove", None))
        from hil.runner import run_scenario

        res = run_scenario(sc, out_dir=out, in_process=in_process, gcs=gcs, progress=True, report=report,
                           sinks=[live] if live is not None else [], early=early)
    finally:
        if early is not None:
            early.close()  # what the run did not take over (it failed before): ended
        if live is not None:
            live.close()
    print(f"{res.steps} steps, {res.sim_time:.2f} s of sim time in {res.wall_time:.2f} s "
          f"({res.real_time_factor:.1f}x real time)")
    print(f"log: {res.mcap_path}")
    if report and (out / "report.html").is_file():
        print(f"report: {out / 'report.html'}")
    if res.exit_reason == "interrupted":
        return _interrupted(res)
    if not res.ok:
        print(f"ddmr-hil: run failed: {res.error}", file=sys.stderr)
        return EXIT_RUN_FAILED
    if res.exit_reason != "completed":  # e.g. completed_with_faults: stalls or bus faults, in /events
        print(f"ddmr-hil: warning: run {res.exit_reason.replace('_', ' ')}: see /events in {res.mcap_path}",
              file=sys.stderr)
    return 0


# Commands after which the process ends at once when main() returns: their logs are closed and
# their processes ended by then, and the interpreter's teardown (~80 ms with numpy, python-can,
# mcap and fmpy loaded) would be pure exit time of every run. Not for the others (a sweep's Dask
# cluster ends in an atexit handler).
FAST_EXIT_COMMANDS = ("run", "controller", "plant", "demo")


def entry() -> None:
    """The ``ddmr-hil`` command (and ``python -m hil.cli``)."""
    argv = sys.argv[1:]
    status = exit_status(lambda: main(argv))
    if _command_of(argv) in FAST_EXIT_COMMANDS:
        exit_now(status)
    sys.exit(status)


def exit_status(run: Callable[[], int]) -> int:
    """``run()``'s exit status, also when it ends by sys.exit (argparse's errors, the SIGTERM handler
    of the controller process), whose message is printed as the interpreter would."""
    try:
        return run()
    except SystemExit as e:
        if e.code is None or isinstance(e.code, int):
            return e.code or 0
        print(e.code, file=sys.stderr)
        return 1


def exit_now(status: int) -> None:
    """End the process with ``status`` now: stdio flushed, no interpreter teardown."""
    import os

    if "logging" in sys.modules:
        sys.modules["logging"].shutdown()
    for f in (sys.stdout, sys.stderr):
        try:
            f.flush()
        except (OSError, ValueError):
            pass
    os._exit(status)


if __name__ == "__main__":
    entry()
