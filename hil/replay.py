"""``ddmr-hil replay RUN.mcap``: a recorded run, checked or played back.

``--check``  feeds a fresh controller (built from the scenario attached to the
             log) the recorded Sync, WheelFeedback and pose frames, step by
             step, offline, with the ground station's recorded parameter sets
             and arm/disarm applied at their steps, and compares its
             TorqueCommand bytes and torques with the recorded ones bit for
             bit. Exit 0 when all equal, else 1 naming the first step and the
             values that differ. This is the determinism proof of a run. A
             partial log (its writer killed: no footer) is checked as far as
             it goes but exits 1, saying so: what is not in the log is not
             proven.
``--bus URL`` puts the recorded CAN frames back on a bus, in order, paced to
             the recorded sim time (``--pace realtime``) or as fast as the bus
             takes them (``--pace fast``), as python-can's player does.
``--plant``  re-simulates the FMU open loop from the recorded torques,
             disturbances and parameter events, and reports the largest
             difference from the recorded states.
"""
from __future__ import annotations

import json
import sys
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

import can

from hil.frames import COUNTER_MODULO, FEEDBACK_ID, SYNC_ID, TORQUE_ID, FrameCodec
from logs.reader import LogError, load_run
from logs.topics import CAN_RAW, CONTROLLER_EVENTS, CONTROLLER_STATE, MAVLINK_ODOMETRY, PLANT_STATE

NEEDED = (CAN_RAW, MAVLINK_ODOMETRY, CONTROLLER_STATE, PLANT_STATE)


def add_parser(sub) -> None:
    p = sub.add_parser("replay", help="check a run's determinism, replay its frames, or re-simulate its plant",
                       description=__doc__, formatter_class=__import__("argparse").RawDescriptionHelpFormatter)
    p.add_argument("run", help="a run.mcap written by ddmr-hil run")
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--check", action="store_true", help="recompute every torque offline and compare bit for bit")
    mode.add_argument("--bus", metavar="URL", help="put the recorded CAN frames back on this bus")
    mode.add_argument("--plant", action="store_true", help="re-simulate the FMU open loop from the recorded torques")
    p.add_argument("--pace", choices=("realtime", "fast"), default="realtime", help="with --bus (default realtime)")
    p.add_argument("--tolerance", type=float, default=1e-9, help="with --plant: largest state difference accepted")
    p.set_defaults(handler=run)


def run(args) -> int:
    path = Path(args.run)
    if args.check:
        res = check(path)
        print(res.message)
        return 0 if res.ok else 1
    if args.bus:
        n = play(path, args.bus, pace=args.pace)
        print(f"{path}: put {n} frames on {args.bus}")
        return 0
    diff = resimulate(path)
    worst = max(diff.values())
    print(f"{path}: open-loop re-simulation, largest difference per state: "
          + ", ".join(f"{k} {v:.3g}" for k, v in diff.items()))
    return 0 if worst <= args.tolerance else 1


@dataclass
class CheckResult:
    ok: bool
    steps: int
    message: str
    first_step: int | None = None


def _load(path: Path, needed=NEEDED):
    run = load_run(path)
    run.require(*needed)
    if "scenario.toml" not in run.attachments:
        raise LogError(f"{path}: no scenario.toml attachment: not a ddmr-hil run log")
    return run


def _scenario(run, path: Path):
    from hil.scenario import parse_scenario

    text = run.attachments["scenario.toml"].decode()
    sc = parse_scenario(tomllib.loads(text), path=f"{path}!scenario.toml", text=text)
    ctrl = run.metadata.get("run", {}).get("controller")
    return sc.with_overrides(controller=ctrl) if ctrl and ctrl != sc.controller_name else sc


def _operator_events(run) -> dict[int, list[tuple[str, str]]]:
    """Parameter sets and arm/disarm from the ground station, by the step they came before."""
    if not run.has(CONTROLLER_EVENTS):
        return {}
    ev = run.table(CONTROLLER_EVENTS)
    out: dict[int, list[tuple[str, str]]] = {}
    for step, kind, detail in zip(ev["before_step"], ev["kind"], ev["detail"]):
        out.setdefault(int(step), []).append((kind, detail))
    return out


def check(path: str | Path) -> CheckResult:
    from hil.mavlink import PoseCodec
    from hil.node import ControllerNode, Pose, build_controller

    path = Path(path)
    run = _load(path)
    sc = _scenario(run, path)
    ctrl = build_controller(sc.controller_name, sc.controller_settings, sc.trajectory, sc.control_period)
    mode = run.metadata.get("run", {}).get("transport", "")
    node = ControllerNode(ctrl, armed=True, stale_after=sc.drive_timeout)
    codec, poses = FrameCodec(), PoseCodec()
    raw = run.table(CAN_RAW)
    odo = run.table(MAVLINK_ODOMETRY)
    states = run.table(CONTROLLER_STATE)
    pose_by_us = {int(us): bytes.fromhex(h) for us, h in zip(odo["time_usec"], odo["raw"])}
    events = _operator_events(run)
    recorded_cmds = [bytes.fromhex(d) for d, i, s in zip(raw["data"], raw["arbitration_id"], raw["sender"])
                     if i == TORQUE_ID and s == "controller"]
    feedback = None
    step_i = 0
    for data_hex, fid, sender in zip(raw["data"], raw["arbitration_id"], raw["sender"]):
        if sender != "sim":
            continue
        msg = can.Message(arbitration_id=int(fid), data=bytes.fromhex(data_hex), is_extended_id=False)
        if fid == FEEDBACK_ID:
            feedback = codec.decode(msg)
            continue
        if fid != SYNC_ID:
            continue
        sync = codec.decode(msg)
        k = int(sync.signals["step"])
        t = node.sync_time(sync)
        if t is None:  # a Sync older than the newest (a delayed frame): the controller ignored it too
            continue
        us = round(t * 1e6)
        for kind, detail in events.get(step_i, []):
            if kind == "param_set":
                name, value = detail.split("=", 1)
                ctrl.set_param(name, float(value))
            else:
                node.armed = detail == "armed"
        fb = feedback if feedback is not None and int(feedback.signals["counter"]) == k % COUNTER_MODULO else None
        feedback = None
        p = poses.decode(pose_by_us[us]) if us in pose_by_us else None
        cmd = node.step_at(k, t, fb, Pose(p.t, p.x, p.y, p.psi, p.v, p.w) if p else None)
        if step_i >= len(recorded_cmds) or step_i >= len(states["tau_L"]):
            break
        got = ctrl.state()
        want = (states["tau_L"][step_i], states["tau_R"][step_i])
        if bytes(cmd.data) != recorded_cmds[step_i] or (got["tau_L"], got["tau_R"]) != want:
            return CheckResult(False, step_i, (
                f"{path}: replay differs at step {k} (t = {t:.6f} s): recomputed tau_L, tau_R = "
                f"{got['tau_L']!r}, {got['tau_R']!r} (frame {bytes(cmd.data).hex()}), recorded "
                f"{want[0]!r}, {want[1]!r} (frame {recorded_cmds[step_i].hex()})"), first_step=k)
        step_i += 1
    if step_i == 0:
        return CheckResult(False, 0, f"{path}: no step to replay (no Sync frames sent by the sim side)")
    if run.partial:  # what is there is checked, but it is not the whole run: not a proof of it
        return CheckResult(False, step_i, f"{path}: partial log (cut short: no footer, no run summary): only the "
                           f"first {step_i} of the scenario's {sc.steps} steps are in it; those {step_i} replayed "
                           "with every torque equal bit for bit, the rest of the run cannot be checked")
    return CheckResult(True, step_i, f"{path}: {step_i} steps replayed, every torque equal bit for bit"
                       + (f" ({mode})" if mode else ""))


def play(path: str | Path, bus_spec: str, *, pace: str = "realtime") -> int:
    from hil.canbus.spec import open_bus

    path = Path(path)
    run = _load(path, (CAN_RAW,))
    raw = run.table(CAN_RAW)
    n = 0
    with open_bus(bus_spec, send_only=True) as bus:  # a player never reads: it must not hold the bus
        wall0 = time.monotonic()
        for t, fid, data_hex, ext, fd in zip(raw["t"], raw["arbitration_id"], raw["data"], raw["is_extended"],
                                             raw["is_fd"]):
            if pace == "realtime":
                delay = wall0 + float(t) - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            bus.send(can.Message(arbitration_id=int(fid), data=bytes.fromhex(data_hex), is_extended_id=bool(ext),
                                 is_fd=bool(fd)))
            n += 1
    return n


def resimulate(path: str | Path) -> dict[str, float]:
    """Largest |recorded - re-simulated| per state over the run, open loop."""
    from plant_fmu.plant import Plant

    path = Path(path)
    run = _load(path, (PLANT_STATE,))
    settings = json.loads(run.attachments["settings.json"])
    st = run.table(PLANT_STATE)
    dt = float(settings["control_period"])
    names = ("x", "y", "psi", "v", "w")
    worst = dict.fromkeys(names, 0.0)
    with Plant(settings["plant"]) as plant:
        for i in range(len(st["t"])):
            o = plant.outputs()
            for n in names:
                worst[n] = max(worst[n], abs(getattr(o, n) - float(st[n][i])))
            for scale in ("scale_mass", "scale_inertia", "scale_friction"):
                value = float(st[scale][i])
                if plant.get(scale) != value:
                    plant.set_tunable(scale, value)
            plant.step(dt, float(st["tau_L"][i]), float(st["tau_R"][i]), xi_L=float(st["xi_L"][i]),
                       xi_R=float(st["xi_R"][i]))
    return worst


if __name__ == "__main__":
    from hil.cli import main

    sys.exit(main(["replay", *sys.argv[1:]]))
