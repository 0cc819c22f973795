"""Scenario files (TOML): what one run is, validated on load.

A scenario names the trajectory, the controller and its settings, the plant's
parameters and options, the control period and the FMU's internal step, the
duration, events at given times, sensor noise with its seed, the drives'
timeout and the bus. Every error names the file, the key and the bad value
(``ScenarioError``); the CLI prints it and exits with status 2.

Every table's keys are declared once, below (``RUN``, ``START``, ``NOISE``,
``DISTURBANCE``, ``DRIVES``, ``EVENT``; ``[faults]`` in hil.faults) with the
machinery of controller.params, and validated with it; the reference with
every key's type, default, range, unit and meaning is generated from those
declarations: docs/scenario.md (``ddmr-hil schema scenario``).
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from controller.params import REQUIRED, Param, Section, unknown_key_reason
from ddmr_errors import FileKeyError
from hil import fit_store
from hil.faults import Faults, parse_faults

# every run and controller process loads its scenario here first: from now on the fractional
# operator's fits are kept on disk (scipy's import and the fit, 0.2-0.3 s a process, once)
fit_store.install()

DEFAULT_BUS = "socket:"  # the project's own bus on a fresh per-run channel


class ScenarioError(FileKeyError):
    """A scenario that cannot run: names the file, the key and the value."""

    unnamed = "<scenario>"


@dataclass(frozen=True)
class Event:
    t: float
    set: dict[str, float] = field(default_factory=dict)
    disturbance: str | None = None  # "on" | "off"

    def describe(self) -> str:
        parts = [f"{k}={v}" for k, v in self.set.items()]
        if self.disturbance:
            parts.append(f"disturbance={self.disturbance}")
        return ", ".join(parts)


@dataclass(frozen=True)
class Scenario:
    path: str
    text: str
    name: str
    duration: float
    control_period: float
    mode: str
    speed: float
    bus: str
    answer_timeout: float
    trajectory: dict[str, Any]
    start: dict[str, float]
    controller: dict[str, Any]
    plant: dict[str, Any]
    noise: dict[str, float]
    disturbance: dict[str, Any]
    drive_timeout: float
    events: tuple[Event, ...]
    faults: Faults = Faults()

    @property
    def controller_name(self) -> str:
        return self.controller["name"]

    @property
    def controller_settings(self) -> dict[str, Any]:
        return {k: v for k, v in self.controller.items() if k != "name"}

    @property
    def steps(self) -> int:
        return int(round(self.duration / self.control_period))

    def plant_params(self) -> dict[str, Any]:
        """FMU parameters: the [plant] table plus the start state as x0..w0."""
        p = dict(self.plant)
        for k in ("x", "y", "psi", "v", "w"):
            p[f"{k}0"] = self.start[k]
        return p

    def with_overrides(self, *, controller: str | None = None, bus: str | None = None,
                       mode: str | None = None, duration: float | None = None) -> "Scenario":
        """The same scenario with command-line overrides, validated like the file."""
        data = tomllib.loads(self.text)
        if controller and controller != self.controller_name:
            data["controller"] = switch_controller(data.get("controller", {}), controller)
        run = data.setdefault("run", {})
        if bus:
            run["bus"] = bus
        if mode:
            run["mode"] = mode
        if duration is not None:
            run["duration"] = duration
        return parse_scenario(data, path=self.path, text=_dump(data))


def switch_controller(table: Mapping[str, Any], name: str) -> dict[str, Any]:
    """The [controller] table for another controller, keeping the settings it knows too
    (a study's model_scale or gains), so a comparison is like for like."""
    from controller.settings import SCHEMAS

    known = set(SCHEMAS[name].names()) if name in SCHEMAS else set()
    return {"name": name, **{k: v for k, v in table.items() if k != "name" and k in known}}


def _dump(data: Mapping[str, Any]) -> str:
    import tomli_w

    return tomli_w.dumps(data)


MODES = ("lockstep", "realtime")
MIN_CONTROL_PERIOD = 1e-6  # s: the Sync frame's clock ticks in microseconds
MAX_CONTROL_PERIOD = 1.0  # s: slower is no longer a velocity loop
MAX_STEPS = 2 ** 32 - 1  # the Sync frame's step counter is 32 bits


def _control_period_rule(dt: float) -> str | None:
    if not MIN_CONTROL_PERIOD <= dt <= MAX_CONTROL_PERIOD:
        return f"must be between {MIN_CONTROL_PERIOD:g} s (1 us) and {MAX_CONTROL_PERIOD:g} s"
    if abs(dt * 1e6 - round(dt * 1e6)) > 1e-6:
        return "must be a whole number of microseconds (the Sync frame carries sim time in us)"
    return None


def _bus_rule(spec: str) -> str | None:
    if spec == DEFAULT_BUS:
        return None
    from hil.canbus.spec import BusSpecError, parse_bus_spec

    try:
        parse_bus_spec(spec)
    except BusSpecError as e:
        return str(e)
    return None


def _check_run(run: dict[str, Any], err, dot: str) -> None:
    if run["control_period"] > run["duration"]:
        raise err(f"{dot}control_period", run["control_period"], f"longer than {dot}duration")
    if run["duration"] / run["control_period"] > MAX_STEPS:
        raise err(f"{dot}duration", run["duration"], f"more than {MAX_STEPS} control steps of "
                  f"{run['control_period']:g} s (the Sync frame counts steps in 32 bits)")


def _check_event(ev: dict[str, Any], err, dot: str) -> None:
    if not ev["set"] and ev["disturbance"] is None:
        raise err(dot.rstrip("."), {k: v for k, v in ev.items() if v is not None and v != {}},
                  "does nothing: give set = {...} or disturbance")


def standard_deviation_rule(std: float) -> str | None:
    return "a standard deviation cannot be negative" if std < 0 else None


_POSITIVE = {"lo": 0.0, "lo_open": True}
RUN = Section("run", (
    Param("duration", float, 120.0, "simulated time of the run", "s", **_POSITIVE),
    Param("control_period", float, 0.01, "control period and CAN Sync period: 1 us to 1 s, a whole number of "
          "us (the Sync frame carries sim time in us); also the FMU's communication step", "s",
          lo=MIN_CONTROL_PERIOD, hi=MAX_CONTROL_PERIOD, rule=_control_period_rule),
    Param("mode", str, "lockstep", "lockstep: as fast as the stack goes, every answer awaited; realtime: paced "
          "against the wall clock", choices=MODES),
    Param("speed", float, 1.0, "real-time factor target in realtime mode", **_POSITIVE),
    Param("bus", str, DEFAULT_BUS, "the CAN bus (hil.canbus.spec); the default is the project's own bus on a fresh "
          "per-run channel", rule=_bus_rule),
    Param("answer_timeout", float, 5.0, "wall time: a controller silent this long is declared hung", "s",
          **_POSITIVE),
), "how long, how fast and over which bus", (_check_run,))
START = Section("start", (
    Param("x", float, 2.2, "initial x of the controlled point", "m"),
    Param("y", float, -0.2, "initial y of the controlled point", "m"),
    Param("psi", float, math.pi / 2, "initial heading", "rad", doc_default="pi/2"),
    Param("v", float, 0.0, "initial linear speed", "m/s"),
    Param("w", float, 0.0, "initial angular rate", "rad/s"),
), "the robot's initial state")
NOISE = Section("noise", (
    Param("sigma_v", float, 0.0, "standard deviation of the noise on the measured v", "m/s", lo=0.0,
          rule=standard_deviation_rule),
    Param("sigma_w", float, 0.0, "standard deviation of the noise on the measured w", "rad/s", lo=0.0,
          rule=standard_deviation_rule),
    Param("seed", int, 0, "seed of the noise generator"),
), "sensor noise on the measured v, w")
DISTURBANCE = Section("disturbance", (
    Param("a", float, 0.0, "amplitude of the sine", "N m"),
    Param("omega", float, 0.0, "angular frequency of the sine", "rad/s"),
    Param("b", float, 0.0, "constant offset", "N m"),
    Param("on", bool, True, "on from the start (events switch it)"),
), "xi(t) = a sin(omega t) + b added to both wheel torques (paper 6.4) while on")
DRIVES = Section("drives", (
    Param("timeout", float, 0.05, "sim time: zero torque when the newest valid command is older", "s",
          **_POSITIVE),
), "the virtual drives")
EVENT = Section("events", (
    Param("t", float, REQUIRED, "when (within the run)", "s", missing="every event needs a time"),
    Param("set", dict, {}, "tunable FMU parameters to set, e.g. { scale_mass = 1.5 } (scale factors > 0)",
          item=float, doc_default="none"),
    Param("disturbance", str, None, "switch the disturbance", choices=("on", "off"), doc_default="unchanged"),
), "one or more changes at time t", (_check_event,))
# The open tables' own key; the rest of each is its library's (make_trajectory, make_controller)
TRAJECTORY_KIND = Param("kind", str, "circle", "the trajectory: circle, concentric, line, figure8, waypoints "
                        "(controller.trajectories); the table's other keys are its own")
CONTROLLER_NAME = Param("name", str, "fo-sta-ac", "the controller: fo-sta-ac, sta-ac, smc-ac, pi or an installed "
                        "plugin's; the table's other keys are its settings")
OPEN_SECTIONS = {"trajectory": "kind [\"circle\"] and that trajectory's own keys (tables below)",
                 "controller": "name [\"fo-sta-ac\"] and that controller's settings (docs/settings.md)",
                 "plant": "FMU parameters (plant_fmu.PARAMETERS, table below)",
                 "scenario": "about the file: name [the file's stem] and a paper study's keys (claim, compare, "
                             "verdict, sensitivity: hil/paper.py)"}
SECTIONS = {s.name: s for s in (RUN, START, NOISE, DISTURBANCE, DRIVES)}
TABLES = ("run", "trajectory", "start", "controller", "plant", "noise", "disturbance", "drives", "events",
          "faults")  # every table of a scenario; [scenario] (about the file) is known too but not listed


def read_toml(p: Path, error: type[ScenarioError] = ScenarioError) -> tuple[str, dict[str, Any]]:
    """A TOML file's text and data; a missing, unreadable or malformed file raises `error`."""
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise error(p, "<file>", str(p), "no such file") from None
    except OSError as e:
        raise error(p, "<file>", str(p), f"cannot read: {e.strerror}") from None
    except UnicodeDecodeError as e:  # a binary file, or text in another encoding: TOML is UTF-8
        raise error(p, "<file>", str(p), f"not UTF-8 text (byte 0x{e.object[e.start]:02x} at offset {e.start}); "
                    "TOML files are UTF-8") from None
    try:
        return text, tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise error(p, "<toml>", None, f"not valid TOML: {e}") from None


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file; ScenarioError names what is wrong."""
    p = Path(path)
    text, data = read_toml(p)
    if not data:  # not "all defaults": an empty (or truncated, or wrong) file is a mistake, not a 120 s circle
        raise ScenarioError(p, "run.duration", None, "missing: the file is empty (no table, no key); give at least "
                            "[run] duration = <s> (see scenarios/circle.toml)")
    return parse_scenario(data, path=str(p), text=text)


def parse_scenario(data: Mapping[str, Any], *, path: str = "<scenario>", text: str | None = None) -> Scenario:
    def err(key: str, value: Any, reason: str) -> ScenarioError:
        return ScenarioError(path, key, value, reason)

    for sec in data:
        if sec not in TABLES and sec != "scenario":
            raise err(sec, data[sec], unknown_key_reason(sec, sorted(TABLES), "section"))
    for sec in (*SECTIONS, *OPEN_SECTIONS):
        if sec in data and not isinstance(data[sec], Mapping):
            raise err(sec, data[sec], "must be a table")

    meta = dict(data.get("scenario", {}))
    run = RUN.validate(data.get("run", {}), err)
    start = START.validate(data.get("start", {}), err)
    noise = NOISE.validate(data.get("noise", {}), err)
    dist = DISTURBANCE.validate(data.get("disturbance", {}), err)
    drives = DRIVES.validate(data.get("drives", {}), err)

    # open tables: their own libraries validate them (_check_with_libraries)
    trajectory = dict(data.get("trajectory", {}))
    trajectory.setdefault("kind", TRAJECTORY_KIND.default)
    controller = dict(data.get("controller", {}))
    controller.setdefault("name", CONTROLLER_NAME.default)
    plant = dict(data.get("plant", {}))
    for k, v in plant.items():
        if isinstance(v, float) and not math.isfinite(v):
            raise err(f"plant.{k}", v, "must be a finite number")

    events = _events(data.get("events", []), run["duration"], err)
    faults = parse_faults(data.get("faults"), run["duration"], err)
    sc = Scenario(
        path=path, text=text if text is not None else _dump(data),
        name=str(meta.get("name", Path(path).stem)),
        duration=run["duration"], control_period=run["control_period"], mode=run["mode"], speed=run["speed"],
        bus=run["bus"], answer_timeout=run["answer_timeout"], trajectory=trajectory, start=start,
        controller=controller, plant=plant, noise=noise, disturbance=dist, drive_timeout=drives["timeout"],
        events=events, faults=faults,
    )
    _check_with_libraries(sc, err)
    return sc


def _check_h_max(sc: Scenario, err) -> None:
    """Bound the FMU's internal steps per control period: a tiny h_max would hold the run in one doStep."""
    from plant_fmu.plant import MAX_INTERNAL_STEPS

    h_max = sc.plant.get("h_max")
    if h_max is not None and (isinstance(h_max, bool) or not isinstance(h_max, (int, float))):
        raise err("plant.h_max", h_max, "must be a number of seconds")
    if h_max is None or not h_max > 0:
        return  # the FMU names a non-positive h_max itself
    n = sc.control_period / h_max  # may be inf for a subnormal h_max
    if not math.ceil(min(n, 1e300) - 1e-9) <= MAX_INTERNAL_STEPS:
        raise err("plant.h_max", h_max, f"needs {n:.3g} internal RK4 steps per control period of "
                  f"{sc.control_period:g} s; at most {MAX_INTERNAL_STEPS}: h_max >= "
                  f"{sc.control_period / MAX_INTERNAL_STEPS:g} s")


def _events(raw: Any, duration: float, err) -> tuple[Event, ...]:
    out = []
    for i, ev in enumerate(Param("events", list, item=EVENT).check(raw, "events", err)):
        if not 0 <= ev["t"] <= duration:
            raise err(f"events[{i}].t", ev["t"], f"outside the run (0 to {duration} s)")
        out.append(Event(t=ev["t"], set=ev["set"], disturbance=ev["disturbance"]))
    return tuple(sorted(out, key=lambda e: e.t))


def _check_with_libraries(sc: Scenario, err) -> None:
    """Let each library validate its own section, and name the file on failure."""
    from controller import SettingsError, make_controller, make_trajectory
    from plant_fmu.plant import PARAMETERS

    traj_params = {k: v for k, v in sc.trajectory.items() if k != "kind"}
    try:
        traj = make_trajectory(sc.trajectory["kind"], traj_params)
    except SettingsError as e:
        key = e.key if e.key not in (None, "trajectory", "kind") else "kind"
        raise err(f"trajectory.{key}", e.value, e.reason) from None
    try:
        make_controller(sc.controller_name, sc.controller_settings, traj, sc.control_period)
    except SettingsError as e:
        key = e.key if e.key not in (None, "controller", "name") else "name"
        raise err(f"controller.{key}", e.value, e.reason) from None
    tunable = {n for n, info in PARAMETERS.items() if getattr(info, "tunable", False)}
    for k, v in sc.plant.items():
        if k not in PARAMETERS or k in ("x0", "y0", "psi0", "v0", "w0"):
            raise err(f"plant.{k}", v, "unknown plant parameter; known: "
                      + ", ".join(n for n in PARAMETERS if n not in ("x0", "y0", "psi0", "v0", "w0")))
    _check_h_max(sc, err)
    for i, ev in enumerate(sc.events):
        for k, v in ev.set.items():
            if k not in tunable:
                raise err(f"events.set.{k}", v, f"not a tunable plant parameter; tunable: {', '.join(sorted(tunable))}")
            if not v > 0:
                raise err(f"events.set.{k}", v, "scale factors must be > 0")
