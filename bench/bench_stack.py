"""The whole stack: throughput, where a step's time goes, memory, against the goals.

Runs scenarios/circle.toml through hil.runner.run_scenario, each run in a
fresh interpreter (so no run inherits another's heap, caches or chunk buffers):

- throughput: 100 Hz control over 120 s of sim time and 1 kHz control over
  RATES["1khz"] s (shortened to keep the bench bounded), each in-process, as a
  separate controller process on the default bus (socket:, a fresh channel and
  broker per run) and on python-can-remote's hub, each with and without
  recording; baseline: the in-process run of the same rate and recording;
- where a step goes: the same runs again (in-process and full stack, with
  recording) with every component's method wrapped by a timer that charges
  each call's exclusive time to its component (the probe, ``_Probe``); the
  runner's side only: the controller process is measured by its CPU time
  (getrusage of the waited child), and one more run profiles it with cProfile
  (``DDMR_HIL_PROFILE_CONTROLLER``) for its split;
- peak memory (VmHWM) of the runner and of the controller process of the
  120 s runs;
- one verdict figure per goal: the full stack (separate process, default bus,
  MAVLink pose link, recording) >= 100x real time at 100 Hz, >= 10x at
  1 kHz, and no more than 3x slower than the in-process run;
- the wall time of ``ddmr-hil paper --quick`` once hil/paper.py exists.

What each figure means: bench/README.md.
"""
from __future__ import annotations

import math
import os
import pstats
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bench._common import ROOT, proc_usage, remote_hub, run_child, scenario_variant

CIRCLE = ROOT / "scenarios" / "circle.toml"
#: label -> (control period s, sim duration s); 1 kHz shortened from 120 s to keep the bench near 4 minutes
RATES = {"100hz": (0.01, 120.0), "1khz": (0.001, 5.0)}
TRANSPORTS = ("in_process", "socket", "remote")
GOAL_RTF = {"100hz": 100.0, "1khz": 10.0}
GOAL_SLOWDOWN = 3.0
PROBE_DURATION = {"100hz": 30.0, "1khz": 3.0}  # s of sim time of the probed runs (per-step costs settle fast)
PROFILE_DURATION = 10.0  # s of sim time of the cProfile'd controller run (100 Hz)

#: the probe's components, in the order of a step, with what each covers
COMPONENTS = {
    "fmu_dostep": "the FMU's fmi2DoStep itself (the ctypes call into the model)",
    "fmu": "Plant.step + Plant.outputs less the doStep (setReal, getReal, ctypes glue)",
    "can_codec": "FrameCodec encode/decode of Sync, WheelFeedback, TorqueCommand (codecs generated from the DBC, "
                 "CRC; each frame decoded once a step, by its first reader; where the codec is compiled, the "
                 "sim side's Sync and WheelFeedback encodes are inside its sim_outgoing call: sim_side's)",
    "sim_side": "SimSide's own code: events, sensor noise (drawn in blocks), drives, reference sample, the rows "
                "(compiled: the step's two frames, encodes included, and its pose in one C call, "
                "hil/wire_native.c sim_outgoing, and advance's three rows in another, sim_rows)",
    "pose_codec": "in-process: PoseCodec encode + decode of the step's ODOMETRY (struct framing, "
                  "byte-identical to pymavlink's)",
    "controller_node": "in-process: ControllerNode (frame handling, wheel speeds to v, w, staleness, state record)",
    "controller_law": "in-process: Controller.step (the FO-STA-AC law)",
    "pose_send": "full stack: PoseSender.send (ODOMETRY encode + UDP sendto)",
    "bus_send": "full stack: bus.send (or the socket bus's send_many) of WheelFeedback and Sync",
    "bus_wait": "full stack: bus.recv until the TorqueCommand: the controller process's step + bus hops",
    "telemetry": "full stack: reading the controller's /controller/state JSON line from its pipe",
    "recording": "writing every record of the step (the row writers' flush of the held rows, Recorder.write "
                 "of the rest; Foxglove's topics) and holding them until the wait for the controller "
                 "(full stack: with the ODOMETRY decode that only the log needs)",
    "frame_log": "the CAN frame log's records: each frame raw and DBC-decoded, held as rows (the compiled "
                 "frame_rows unpacks each frame's signals itself, in the same call, and puts the frames it "
                 "decoded into the step's decode memo: that unpacking is charged here; a frame's readers after "
                 "it read the memo, with no second decode; one decoded before it, e.g. the TorqueCommand "
                 "by the answer check, is can_codec's)",
    "runner_glue": "the transport's exchange()/send() own lines, the frame fault injectors (idle here)",
}


# ---------------------------------------------------------------------------
# the probe: exclusive time per component, inside a child interpreter
class _Probe:
    """The run's probe (hil.runner.RunProbe): the runner names the callables of each part
    (hil.runner.probe_points) and this wraps them so each call's time, less its wrapped
    callees', is charged to its component; it also marks the loop's start and end.

    ``absorb`` charges everything under the call to its component. With
    ``timing=False`` it only marks the loop (the plain runs).
    """

    def __init__(self, timing: bool = True, relay_pid: int | None = None) -> None:
        self.timing = timing
        self.relay_pid = relay_pid
        self.marks: dict[str, dict] = {}
        self.seconds: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self._child: list[float] = []
        self._absorbing = 0
        self._restore: list[tuple[Any, str, Any]] = []
        self.cpu_seconds: dict[str, float] = {}

    def timed(self, fn, component: str, absorb: bool = False, cpu: bool = False):
        from time import perf_counter, process_time

        probe = self
        probe.seconds.setdefault(component, 0.0)
        probe.calls.setdefault(component, 0)
        if cpu:  # also this process's CPU time inside the call: wall less CPU is time off the core
            inner_fn = self.timed(fn, component, absorb)
            probe.cpu_seconds.setdefault(component, 0.0)

            def cpu_wrapper(*args, **kwargs):
                c0 = process_time()
                try:
                    return inner_fn(*args, **kwargs)
                finally:
                    probe.cpu_seconds[component] += process_time() - c0

            return cpu_wrapper

        def wrapper(*args, **kwargs):
            if probe._absorbing:
                return fn(*args, **kwargs)
            probe._child.append(0.0)
            if absorb:
                probe._absorbing += 1
            t0 = perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                dt = perf_counter() - t0
                if absorb:
                    probe._absorbing -= 1
                inner = probe._child.pop()
                probe.seconds[component] += dt - inner
                probe.calls[component] += 1
                if probe._child:
                    probe._child[-1] += dt

        return wrapper

    def wrap(self, owner, attr: str, component: str, absorb: bool = False, cpu: bool = False) -> None:
        """Wrap owner.attr (a class's own method, a module's function or an instance's attribute;
        the runner checks that it exists)."""
        if not self.timing:
            return
        original = owner.__dict__[attr] if isinstance(owner, type) else getattr(owner, attr)
        setattr(owner, attr, self.timed(original, component, absorb, cpu))
        self._restore.append((owner, attr, original))

    def loop_started(self, transport) -> None:
        self.marks["start"] = _cpu_now(transport, self.relay_pid)

    def loop_ended(self, transport) -> None:
        self.marks["close"] = _cpu_now(transport, self.relay_pid)

    def unwrap(self) -> None:
        for owner, attr, original in reversed(self._restore):
            setattr(owner, attr, original)
        self._restore.clear()


def _cpu_now(transport, relay_pid: int | None) -> dict[str, Any]:
    """CPU time and context switches so far of this process, the controller process and the bus
    relay (the socket bus's broker, or python-can-remote's hub)."""
    now: dict[str, Any] = {"wall": time.perf_counter(), "runner": proc_usage()}
    proc = getattr(transport, "proc", None)
    if proc is not None:
        now["controller"] = proc_usage(proc.pid)
    pid = getattr(getattr(transport, "bus", None), "broker_pid", None) or relay_pid
    if pid:
        now["relay"] = proc_usage(pid)
    return now


def measure(payload: dict[str, Any], result_path: str) -> None:
    """In a child interpreter: one run of the circle scenario; writes the result as JSON."""
    import json

    from hil.runner import run_scenario

    sc = scenario_variant(CIRCLE, duration=payload["duration"], control_period=payload["period"],
                          bus=payload["bus"])
    in_process = payload["transport"] == "in_process"
    probe = _Probe(timing=bool(payload.get("probe")), relay_pid=payload.get("relay_pid"))
    marks = probe.marks
    out = Path(tempfile.mkdtemp(prefix="ddmr-bench-stack-"))
    try:
        res = run_scenario(sc, out_dir=out, in_process=in_process, record=payload["record"], gcs=None,
                           probe=probe, **({"cpu": payload["cpu"]} if "cpu" in payload else {}))
        mcap_bytes = res.mcap_path.stat().st_size if res.mcap_path is not None and res.mcap_path.exists() else 0
    finally:
        shutil.rmtree(out, ignore_errors=True)
    own = proc_usage()
    loop_cpu: dict[str, Any] = {}
    if "start" in marks and "close" in marks:
        a, b = marks["start"], marks["close"]
        loop_cpu["wall"] = b["wall"] - a["wall"]
        for who in ("runner", "controller", "relay"):
            if a.get(who) and b.get(who):
                loop_cpu[who] = {k: b[who][k] - a[who][k] for k in b[who] if k in a[who] and k != "peak_rss_mib"}
    result = {
        "ok": res.ok, "error": res.error, "steps": res.steps, "sim_time": res.sim_time, "wall_time": res.wall_time,
        "rtf": res.real_time_factor, "mcap_bytes": mcap_bytes,
        # between the transport's start and close: the stepping loop without start-up
        "loop_cpu": loop_cpu,
        # peak RSS: this process at the end, the controller process just before it was stopped
        "peak_rss_mib": {"runner": own["peak_rss_mib"],
                         **{who: marks["close"][who]["peak_rss_mib"] for who in ("controller", "relay")
                            if marks.get("close", {}).get(who)}},
        "probe": None if not probe.timing else {"seconds": probe.seconds, "calls": probe.calls,
                                                "cpu_seconds": probe.cpu_seconds},
    }
    Path(result_path).write_text(json.dumps(result))


# ---------------------------------------------------------------------------
# the parent: runs, then figures
def _run(label: str, *, rate: str, transport: str, bus: str, record: bool, probe: bool = False,
         env: dict[str, str] | None = None, hub_pid: int | None = None, duration: float | None = None,
         cpu: str | None = None) -> dict:
    period, default_duration = RATES[rate]
    payload = {"period": period, "duration": duration or default_duration, "transport": transport,
               "bus": bus, "record": record, "probe": probe, **({"cpu": cpu} if cpu is not None else {})}
    if hub_pid:
        payload["relay_pid"] = hub_pid
    t0 = time.perf_counter()
    res = run_child("bench.bench_stack:measure", payload, env=env)
    res["child_wall_s"] = time.perf_counter() - t0
    print(f"[bench_stack] {label}: {res['steps']} steps in {res['wall_time']:.2f} s, "
          f"{res['rtf']:.1f}x real time" + ("" if res["ok"] else f", FAILED: {res['error']}"),
          file=sys.stderr, flush=True)
    return res


def _key(rate: str, transport: str, record: bool) -> str:
    return f"stack.{rate}.{transport}.{'rec' if record else 'norec'}"


def _throughput_figures(runs: dict[str, dict]) -> list[dict]:
    figs = []
    for rate, (period, duration) in RATES.items():
        hz = round(1 / period)
        for record in (False, True):
            for transport in TRANSPORTS:
                key = _key(rate, transport, record)
                r = runs.get(key)
                if r is None or not r["ok"]:
                    continue
                where = {"in_process": "controller called in-process (same frame and MAVLink encodings)",
                         "socket": "controller as its own process on the default bus (socket:, own broker)",
                         "remote": "controller as its own process on python-can-remote's websocket hub"}[transport]
                rec = "with recording (MCAP)" if record else "without recording"
                if transport == "in_process":
                    base = _key(rate, "in_process", False) if record else None
                else:
                    base = _key(rate, "in_process", record)
                common = (f"circle, {hz} Hz control, {duration:g} s sim time"
                          + (" (shortened from 120 s to bound the bench)" if duration != 120.0 else "")
                          + f", {where}, {rec}; wall time includes start-up")
                figs.append({"name": f"{key}.steps_per_s", "value": r["steps"] / r["wall_time"], "unit": "steps/s",
                             "what": f"control steps per wall second: {common}",
                             **({"baseline": f"{base}.steps_per_s"} if base else {})})
                figs.append({"name": f"{key}.rtf", "value": r["rtf"], "unit": "x",
                             "what": f"real-time factor (sim s / wall s): {common}",
                             **({"baseline": f"{base}.rtf"} if base else {})})
    return figs


def _per_step_us(seconds: float, steps: int) -> float:
    return seconds / steps * 1e6 if steps else math.nan


_WRAPPER_COST: list[float] = []


def _wrapper_cost_us(n: int = 200_000) -> float:
    """What the probe adds to one call: a wrapped empty function against the bare one (best of 3)."""
    if not _WRAPPER_COST:
        def empty():
            return None

        wrapped = _Probe().timed(empty, "x")
        best = math.inf
        for _ in range(3):
            t0 = time.perf_counter()
            for _ in range(n):
                empty()
            t1 = time.perf_counter()
            for _ in range(n):
                wrapped()
            t2 = time.perf_counter()
            best = min(best, ((t2 - t1) - (t1 - t0)) / n * 1e6)
        _WRAPPER_COST.append(best)
    return _WRAPPER_COST[0]


def _cost_figures(rate: str, runs: dict[str, dict], probed: dict[str, dict]) -> tuple[list[dict], dict[str, dict]]:
    """Per-step costs of the probed runs and the differences of the plain runs; returns the breakdowns too."""
    figs: list[dict] = []
    breakdowns: dict[str, dict] = {}
    for label, r in probed.items():
        if r is None or not r["ok"] or r["probe"] is None:
            continue
        sec = r["probe"]["seconds"]
        steps = r["steps"]
        loop = r["loop_cpu"]["wall"]  # the transport's start to its close: the stepping loop
        startup = r["wall_time"] - loop
        parts = {c: _per_step_us(sec.get(c, 0.0), steps) for c in COMPONENTS if sec.get(c, 0.0) > 0}
        loop_us = _per_step_us(loop, steps)
        parts["unaccounted"] = loop_us - sum(parts.values())
        breakdowns[label] = {"parts": parts, "loop_us": loop_us, "startup_s": startup, "steps": steps}
        what_run = "in-process" if label == "in_process" else "full stack (process, socket bus)"
        cpu_sec = r["probe"].get("cpu_seconds", {})
        for c, us in parts.items():
            desc = COMPONENTS.get(c, "loop time not inside any probed method (probe overhead included)")
            on_cpu = ""
            if c in cpu_sec:
                on_cpu = f"; {_per_step_us(cpu_sec[c], steps):.0f} us of it on this process's CPU, the rest off the core"
            figs.append({"name": f"stack.{rate}.{label}.cost.{c}_us", "value": us, "unit": "us/step",
                         "what": f"{what_run}, with recording, probed {r['sim_time']:g} s run: {desc} "
                                 f"({100 * us / loop_us:.0f}% of the loop{on_cpu})"})
        figs.append({"name": f"stack.{rate}.{label}.cost.loop_us", "value": loop_us, "unit": "us/step",
                     "what": f"{what_run}, with recording, probed {r['sim_time']:g} s run: wall time per step "
                             "from the transport's start to its close"})
        figs.append({"name": f"stack.{rate}.{label}.startup_s", "value": startup, "unit": "s",
                     "what": f"{what_run}: run wall time before the first step: SimSide (FMU load) + transport start"
                             + (" (controller process up to its /ready line)" if label == "full" else ""),
                     **({"baseline": f"stack.{rate}.in_process.startup_s"} if label == "full" else {})})
        calls = sum(r["probe"]["calls"].values()) / steps
        figs.append({"name": f"stack.{rate}.{label}.cost.probe_overhead_us", "value": calls * _wrapper_cost_us(),
                     "unit": "us/step", "what": f"{what_run}: the probe's own cost inside the parts above: "
                                                f"{calls:.0f} wrapped calls a step times one wrapper's cost "
                                                "(measured here on an empty function)"})

    def diff(a: str, b: str, name: str, what: str) -> None:
        ra, rb = runs.get(a), runs.get(b)
        if ra and rb and ra["ok"] and rb["ok"]:
            figs.append({"name": f"stack.{rate}.cost.{name}_us", "unit": "us/step", "what": what,
                         "value": _per_step_us(ra["wall_time"], ra["steps"]) - _per_step_us(rb["wall_time"], rb["steps"])})

    diff(_key(rate, "in_process", True), _key(rate, "in_process", False), "recording_in_process",
         "plain runs: in-process wall per step with recording less without")
    diff(_key(rate, "socket", True), _key(rate, "socket", False), "recording_full",
         "plain runs: full stack (socket bus) wall per step with recording less without")
    diff(_key(rate, "socket", False), _key(rate, "in_process", False), "separate_process",
         "plain runs, no recording: wall per step of the controller as a process on the socket bus less in-process")
    diff(_key(rate, "remote", False), _key(rate, "socket", False), "remote_vs_socket",
         "plain runs, no recording: wall per step on python-can-remote's hub less on the socket bus")

    for transport in ("socket", "remote"):
        r = runs.get(_key(rate, transport, True))
        if not (r and r["ok"] and r["loop_cpu"]):
            continue
        steps, cpu = r["steps"], r["loop_cpu"]
        relay = "the bus broker" if transport == "socket" else "python-can-remote's hub"
        label = "full" if transport == "socket" else "remote"
        procs = (("runner", "the runner (sim side, recorder)"), ("controller", "the controller process"),
                 ("relay", relay))
        for who, desc in procs:
            u = cpu.get(who)
            if not u:
                continue
            figs.append({"name": f"stack.{rate}.{label}.cpu.{who}_us",
                         "value": _per_step_us(u["user"] + u["system"], steps), "unit": "us/step",
                         "what": f"plain {transport}-bus run with recording: CPU time of {desc} per step "
                                 f"({100 * u['system'] / max(u['user'] + u['system'], 1e-9):.0f}% of it in the "
                                 "kernel), from the transport's start to its close (start-up excluded)"})
            figs.append({"name": f"stack.{rate}.{label}.switches.{who}_per_step",
                         "value": (u.get("voluntary", 0) + u.get("involuntary", 0)) / steps, "unit": "/step",
                         "what": f"the same run: context switches of {desc} per step "
                                 f"({u.get('involuntary', 0) / steps:.2f} of them involuntary: preempted)"})
        busy = sum(cpu[w]["user"] + cpu[w]["system"] for w, _d in procs if cpu.get(w))
        figs.append({"name": f"stack.{rate}.{label}.cpu.busy_cores", "value": busy / cpu["wall"], "unit": "cores",
                     "what": "the same run: CPU seconds of runner + controller + relay per wall second of the loop "
                             "(about 1: lockstep runs the processes one after another, so a step's wall time is "
                             "the sum of their CPU times plus the wake-ups between them)"})
    return figs, breakdowns


_CONTROLLER_PARTS = {  # part of the controller process's step -> [(file suffix, function)], cumulative times
    "law": [("controller/base.py", "step")],
    "node": [("hil/node.py", "on_frame")],  # less the law, the TorqueCommand encode and the pose wait in it
    "can_codec": [("hil/frames.py", "decode"), ("hil/frames.py", "torque_command")],
    "pose_recv": [("hil/controller_process.py", "_pose_for")],
    "telemetry": [("hil/controller_process.py", "emit"), ("hil/controller_process.py", "emit_state_values"),
                  ("hil/controller_process.py", "flush"), ("hil/node.py", "state_record"),
                  ("hil/node.py", "state_values")],
    "bus_send": [("hil/canbus/unix_socket.py", "send")],
}


def _controller_profile_figures(profile: Path, steps: int) -> list[dict]:
    stats = pstats.Stats(str(profile)).stats  # (file, line, func) -> (cc, nc, tottime, cumtime, callers)

    def cumulative(keys: list[tuple[str, str]]) -> float:
        return sum(v[3] for (f, _l, fn), v in stats.items()
                   if any(f.replace(os.sep, "/").endswith(suffix) and fn == name for suffix, name in keys))

    cum = {part: cumulative(keys) for part, keys in _CONTROLLER_PARTS.items()}
    cum["node"] -= cum["law"] + cum["pose_recv"] + cumulative([("hil/frames.py", "torque_command")])
    listed = ("law", "node", "can_codec", "pose_recv", "telemetry", "bus_send")
    busy = sum(cum[p] for p in listed) or math.nan
    figs = []
    for part in listed:
        us = _per_step_us(cum[part], steps)
        figs.append({"name": f"stack.100hz.controller_process.{part}_us", "value": us, "unit": "us/step",
                     "what": f"controller process under cProfile ({PROFILE_DURATION:g} s full-stack run, 100 Hz): "
                             f"cumulative time in {', '.join(n for _s, n in _CONTROLLER_PARTS[part])} per step "
                             f"({100 * cum[part] / busy:.0f}% of the listed parts; cProfile inflates "
                             "Python-heavy parts)"})
    figs.append({"name": "stack.100hz.controller_process.listed_us", "value": _per_step_us(busy, steps),
                 "unit": "us/step", "what": "controller process under cProfile: the listed parts per step "
                                            "(its step's work and its blocking sends; bus.recv waits excluded)"})
    return figs


def _top(parts: dict[str, float], n: int = 3, total: float | None = None) -> str:
    total = total or sum(v for v in parts.values() if v > 0)
    items = sorted(parts.items(), key=lambda kv: -kv[1])[:n]
    return ", ".join(f"{k} {v:.0f} us ({100 * v / total:.0f}%)" for k, v in items)


_BUS_VARIANTS = {
    "shm": "the shm: bus (no broker: the sender writes the frame into shared memory and wakes the receiver itself)",
    "mesh": "the mesh: bus (no broker: a Unix socket between each two nodes, the sender writes to each receiver "
            "under the channel's flock; the kernel's senders)",
}


def _shm_figures(runs: dict[str, dict]) -> list[dict]:
    """The full stack on each broker-less bus (shm:, mesh:) against the same on the default socket: bus, all pinned."""
    figs = []
    for rate, (period, duration) in RATES.items():
        for variant, how in _BUS_VARIANTS.items():
            sock, other = runs.get(_key(rate, "socket", True)), runs.get(_key(rate, variant, True))
            if not (sock and other and sock["ok"] and other["ok"]):
                continue
            what = (f"full stack with recording at {round(1 / period)} Hz, {duration:g} s, on {how}; baseline: the "
                    "same on the default socket: bus")
            figs.append({"name": f"{_key(rate, variant, True)}.rtf", "value": other["rtf"], "unit": "x",
                         "what": "real-time factor: " + what, "baseline": f"{_key(rate, 'socket', True)}.rtf"})
            if sock["loop_cpu"] and other["loop_cpu"]:
                figs.append({"name": f"{_key(rate, variant, True)}.loop_us",
                             "value": _per_step_us(other["loop_cpu"]["wall"], other["steps"]), "unit": "us/step",
                             "what": f"wall per step of the loop (start-up excluded): {what}",
                             "baseline": f"stack.{rate}.socket.rec.loop_us"})
    return figs


def _pinning_figures(runs: dict[str, dict]) -> list[dict]:
    figs = []
    for rate, (period, duration) in RATES.items():
        pinned, unpinned = runs.get(_key(rate, "socket", True)), runs.get(_key(rate, "socket", True) + ".unpinned")
        if not (pinned and unpinned and pinned["ok"] and unpinned["ok"]):
            continue
        what = (f"full stack (socket bus, recording) at {round(1 / period)} Hz, {duration:g} s, with DDMR_HIL_CPU=off: "
                "the runner, controller process and broker on every CPU instead of sharing one (the lockstep "
                "default); baseline: the pinned run")
        figs.append({"name": f"{_key(rate, 'socket', True)}.unpinned.rtf", "value": unpinned["rtf"], "unit": "x",
                     "what": "real-time factor: " + what, "baseline": f"{_key(rate, 'socket', True)}.rtf"})
        if pinned["loop_cpu"] and unpinned["loop_cpu"]:
            us = {k: _per_step_us(r["loop_cpu"]["wall"], r["steps"]) for k, r in (("p", pinned), ("u", unpinned))}
            figs.append({"name": f"stack.{rate}.socket.rec.unpinned.loop_us", "value": us["u"], "unit": "us/step",
                         "what": f"wall per step of the loop (start-up excluded): {what} ({us['p']:.0f} us pinned)",
                         "baseline": f"stack.{rate}.socket.rec.loop_us"})
            figs.append({"name": f"stack.{rate}.socket.rec.loop_us", "value": us["p"], "unit": "us/step",
                         "what": "wall per step of the pinned full-stack loop (start-up excluded)"})
    return figs


# s of sim time of the timed `ddmr-hil run` commands (100 Hz): the goal's own 120 s circle, not a shorter run,
# since the report's time grows with the log (a 1 s run's exit, 1.2 s, stood for a 120 s run's 3 s)
COMMAND_DURATION = RATES["100hz"][1]


def _command_runs(failures: list[str]) -> dict[str, dict]:
    """`ddmr-hil run` as a user types it (controller process, report), timed from the spawn to
    the first step and from the last step to the exit (DDMR_HIL_TIMING_FILE)."""
    exe = Path(sys.executable).with_name("ddmr-hil")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "hil.cli"]
    out: dict[str, dict] = {}
    for label, extra in (("report", []), ("no_report", ["--no-report"]), ("in_process", ["--in-process", "--no-report"])):
        tmp = Path(tempfile.mkdtemp(prefix="ddmr-bench-cmd-"))
        marks = tmp / "timing.txt"
        try:
            t0 = time.time()
            proc = subprocess.run([*cmd, "run", str(CIRCLE), "--duration", f"{COMMAND_DURATION:g}", "--out",
                                   str(tmp / "out"), "--gcs", "none", *extra], cwd=ROOT, stdin=subprocess.DEVNULL,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, timeout=300,
                                  env={**os.environ, "DDMR_HIL_TIMING_FILE": str(marks)})
            t1 = time.time()
            if proc.returncode != 0:
                raise RuntimeError(proc.stderr.decode(errors="replace").strip()[-300:])
            ev = dict(line.split() for line in marks.read_text().splitlines())
            out[label] = {"to_first_step": float(ev["first_step"]) - t0, "to_exit": t1 - float(ev["last_step"]),
                          "total": t1 - t0, "loop": float(ev["last_step"]) - float(ev["first_step"]),
                          **{f"{k}_at": float(ev[k]) - t0 for k in ("controller_spawned", "controller_ready")
                             if k in ev}}
        except Exception as e:
            failures.append(f"ddmr-hil run ({label}): {e}")
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        print(f"[bench_stack] ddmr-hil run ({label}): {out.get(label)}", file=sys.stderr, flush=True)
    return out


def _command_figures(commands: dict[str, dict]) -> list[dict]:
    figs = []
    desc = {"report": "`ddmr-hil run circle.toml --gcs none` (controller process, report.html)",
            "no_report": "the same with --no-report", "in_process": "the same with --in-process --no-report"}
    for label, c in commands.items():
        what = f"{desc[label]}, {COMMAND_DURATION:g} s at 100 Hz: "
        figs.append({"name": f"stack.command.{label}.to_first_step_s", "value": c["to_first_step"], "unit": "s",
                     "what": what + "wall time from spawning the command to its first step (interpreter, imports, "
                                    "scenario, FMU load, controller process up)"})
        figs.append({"name": f"stack.command.{label}.last_step_to_exit_s", "value": c["to_exit"], "unit": "s",
                     "what": what + "wall time from the end of the last step to the command's exit (controller "
                                    "stopped, log closed" + (", report written)" if label == "report" else ")")})
        figs.append({"name": f"stack.command.{label}.total_s", "value": c["total"], "unit": "s",
                     "what": what + f"the whole command ({c['loop']:.2f} s of it stepping)"})
        for k, text in (("controller_spawned", "the controller process spawned"),
                        ("controller_ready", "the controller process ready (its /ready line read)")):
            if f"{k}_at" in c:
                figs.append({"name": f"stack.command.{label}.{k}_s", "value": c[f"{k}_at"], "unit": "s",
                             "what": what + f"wall time from spawning the command to {text}"})
    return figs


def _framework_figures(runs: dict[str, dict], breakdowns: dict[str, dict[str, dict]]) -> list[dict]:
    """Everything but the control law and the FMU's doStep, per step of the plain recorded runs."""
    figs = []
    for rate, (period, _d) in RATES.items():
        bd = breakdowns.get(rate, {})
        law = bd.get("in_process", {}).get("parts", {}).get("controller_law")
        if law is None:
            continue
        for label, transport in (("in_process", "in_process"), ("full", "socket")):
            r = runs.get(_key(rate, transport, True))
            dostep = bd.get(label, {}).get("parts", {}).get("fmu_dostep")
            if not (r and r["ok"] and r["loop_cpu"]) or dostep is None:
                continue
            loop = _per_step_us(r["loop_cpu"]["wall"], r["steps"])
            figs.append({"name": f"stack.{rate}.{label}.framework_us", "value": loop - law - dostep, "unit": "us/step",
                         "what": f"framework overhead per step at {round(1 / period)} Hz, "
                                 f"{'in-process' if label == 'in_process' else 'full stack'} with recording: the plain "
                                 f"run's loop wall per step ({loop:.0f} us, start-up excluded) less the control law "
                                 f"({law:.0f} us, probed in-process: the same law on the same inputs) and the FMU's "
                                 f"doStep ({dostep:.0f} us, probed); goal <= 40 us at 100 Hz"})
            if rate == "100hz" and label == "full":
                fw = loop - law - dostep
                figs.append({"name": "stack.goal.framework_100hz", "value": fw, "unit": "us/step",
                             "what": f"framework overhead per step of the full stack at 100 Hz: {fw:.0f} us; goal "
                                     f"<= 40 us: {'MET' if fw <= 40 else 'NOT MET'} (stack.100hz.full.framework_us)"})
    return figs


def _command_goal(commands: dict[str, dict]) -> list[dict]:
    """The whole command as timed, end to end: no part of it composed from another run."""
    c = commands.get("report")
    if not c:
        return []
    rtf = COMMAND_DURATION / c["total"]
    return [{"name": "stack.goal.command_rtf_100hz", "value": rtf, "unit": "x",
             "what": f"whole `ddmr-hil run` of the {COMMAND_DURATION:g} s circle at 100 Hz (controller process, "
                     f"report), timed from the spawn to the exit: {c['to_first_step']:.2f} s to the first step + "
                     f"{c['loop']:.2f} s of steps + {c['to_exit']:.2f} s to exit = {c['total']:.2f} s; "
                     f"goal >= 25x: {'MET' if rtf >= 25 else 'NOT MET'}"}]


def _goal_figures(runs: dict[str, dict], breakdowns: dict[str, dict[str, dict]]) -> list[dict]:
    figs = []
    for rate, (period, duration) in RATES.items():
        hz = round(1 / period)
        full = runs.get(_key(rate, "socket", True))
        inproc = runs.get(_key(rate, "in_process", True))
        inproc_plain = runs.get(_key(rate, "in_process", False))
        bd = breakdowns.get(rate, {})
        if not (full and full["ok"]):
            continue
        goal = GOAL_RTF[rate]
        met = full["rtf"] >= goal
        budget = period / goal * 1e6
        step_us = _per_step_us(full["wall_time"], full["steps"])
        what = (f"full stack (controller process, default socket bus, MAVLink pose link, recording; no ground "
                f"station) at {hz} Hz, {duration:g} s: {full['rtf']:.1f}x real time; goal >= {goal:g}x: "
                f"{'MET' if met else 'NOT MET'} (a step may take {budget:.0f} us, takes {step_us:.0f} us)")
        if full["loop_cpu"]:
            loop_rtf = full["sim_time"] / full["loop_cpu"]["wall"]
            what += f" ({loop_rtf:.1f}x without start-up)"
        if "full" in bd:
            what += (f"; top costs of the runner's step (probed): "
                     f"{_top(bd['full']['parts'], total=bd['full']['loop_us'])}")
        cpu = full["loop_cpu"]
        if cpu and cpu.get("controller"):
            ctl = _per_step_us(cpu["controller"]["user"] + cpu["controller"]["system"], full["steps"])
            run_cpu = _per_step_us(cpu["runner"]["user"] + cpu["runner"]["system"], full["steps"])
            what += f"; CPU per step: runner {run_cpu:.0f} us, controller process {ctl:.0f} us"
            if cpu.get("relay"):
                what += f", broker {_per_step_us(cpu['relay']['user'] + cpu['relay']['system'], full['steps']):.0f} us"
        if inproc_plain and inproc_plain["ok"]:
            what += (f"; even in-process without recording a step takes "
                     f"{_per_step_us(inproc_plain['wall_time'], inproc_plain['steps']):.0f} us")
        figs.append({"name": f"stack.goal.rtf_{rate}", "value": full["rtf"], "unit": "x", "what": what,
                     "baseline": f"{_key(rate, 'in_process', True)}.rtf"})
        if inproc and inproc["ok"]:
            slow = full["wall_time"] / full["steps"] / (inproc["wall_time"] / inproc["steps"])
            met = slow <= GOAL_SLOWDOWN
            what = (f"full stack's wall per step / in-process's (both with recording, start-up included) at "
                    f"{hz} Hz: {slow:.2f}x "
                    f"slower; goal <= {GOAL_SLOWDOWN:g}x: {'MET' if met else 'NOT MET'}")
            if "full" in bd and "in_process" in bd:
                a, b = bd["full"]["parts"], bd["in_process"]["parts"]
                added = {c: a.get(c, 0.0) - b.get(c, 0.0) for c in set(a) | set(b)}
                added = {c: v for c, v in added.items() if v > 0}
                what += f"; what the separate process adds per step: {_top(added)}"
            figs.append({"name": f"stack.goal.slowdown_{rate}", "value": slow, "unit": "x", "what": what})
    return figs


def _memory_figures(runs: dict[str, dict]) -> list[dict]:
    figs = []
    full, inproc = runs.get(_key("100hz", "socket", True)), runs.get(_key("100hz", "in_process", True))
    if inproc and inproc["ok"]:
        figs.append({"name": "stack.memory.in_process_mib", "value": inproc["peak_rss_mib"]["runner"], "unit": "MiB",
                     "what": f"peak RSS (VmHWM) of the process running the {RATES['100hz'][1]:g} s, 100 Hz circle in-process with "
                             "recording (FMU, controller, recorder in one interpreter)"})
        figs.append({"name": "stack.100hz.mcap_mib", "value": inproc["mcap_bytes"] / 2**20, "unit": "MiB",
                     "what": "size of the MCAP file of that run (zstd chunks)"})
    if full and full["ok"]:
        peak = full["peak_rss_mib"]
        figs.append({"name": "stack.memory.full_stack.runner_mib", "value": peak["runner"], "unit": "MiB",
                     "what": f"peak RSS (VmHWM) of the runner (sim side + recorder) of the {RATES['100hz'][1]:g} s, 100 Hz "
                             "full-stack run", "baseline": "stack.memory.in_process_mib"})
        if "controller" in peak:
            figs.append({"name": "stack.memory.full_stack.controller_mib", "value": peak["controller"], "unit": "MiB",
                         "what": "peak RSS (VmHWM) of the controller process of that run, read just before it "
                                 "was stopped"})
        if "relay" in peak:
            figs.append({"name": "stack.memory.full_stack.broker_mib", "value": peak["relay"], "unit": "MiB",
                         "what": "peak RSS of that run's bus broker (the C broker by default)"})
    return figs


def _paper_figure() -> list[dict]:
    if not (ROOT / "hil" / "paper.py").exists():
        print("[bench_stack] hil/paper.py does not exist yet: no figure for `ddmr-hil paper --quick`",
              file=sys.stderr, flush=True)
        return []
    exe = Path(sys.executable).with_name("ddmr-hil")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "hil.cli"]
    out = Path(tempfile.mkdtemp(prefix="ddmr-bench-paper-"))
    try:
        t0 = time.perf_counter()
        proc = subprocess.run([*cmd, "paper", "--quick", "--out", str(out)], cwd=ROOT, stdin=subprocess.DEVNULL,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, timeout=600)
        wall = time.perf_counter() - t0
    finally:
        shutil.rmtree(out, ignore_errors=True)
    if proc.returncode != 0:
        raise RuntimeError(f"ddmr-hil paper --quick exited with {proc.returncode}: "
                           + proc.stderr.decode(errors="replace").strip()[-500:])
    return [{"name": "stack.paper_quick_s", "value": wall, "unit": "s",
             "what": "wall time of `ddmr-hil paper --quick` (the paper's studies, shortened), start to exit"}]


def run() -> list[dict]:
    runs: dict[str, dict] = {}
    probed: dict[str, dict[str, dict]] = {rate: {} for rate in RATES}
    failures: list[str] = []

    def attempt(key: str, store: dict, **kw) -> None:
        try:
            r = _run(key, **kw)
        except Exception as e:  # one broken configuration must not hide the others
            failures.append(f"{key}: {e}")
            print(f"[bench_stack] {key} FAILED: {e}", file=sys.stderr, flush=True)
            return
        if not r["ok"]:
            failures.append(f"{key}: {r['error']}")
        store[key.rsplit("/", 1)[-1]] = r

    profile_dir = Path(tempfile.mkdtemp(prefix="ddmr-bench-prof-"))
    try:
        with remote_hub() as (remote_spec, hub_pid):
            for rate in RATES:
                # the runs of one rate back to back, so they see about the same machine load
                for record in (False, True):
                    for transport in TRANSPORTS:
                        bus = remote_spec if transport == "remote" else "socket:"
                        attempt(_key(rate, transport, record), runs, rate=rate, transport=transport, bus=bus,
                                record=record, hub_pid=hub_pid if transport == "remote" else None)
                # the same full stack without the one-CPU pinning of lockstep runs
                attempt(_key(rate, "socket", True) + ".unpinned", runs, rate=rate, transport="socket",
                        bus="socket:", record=True, cpu="off")
                # and on the broker-less shm: bus (hil.canbus.shm): what the broker's hops cost a step
                attempt(_key(rate, "shm", True), runs, rate=rate, transport="socket",
                        bus=f"shm:bench-stack-{os.getpid()}-{rate}", record=True)
                # and on the mesh: bus (hil.canbus.mesh): no broker, and the kernel's senders
                attempt(_key(rate, "mesh", True), runs, rate=rate, transport="socket",
                        bus=f"mesh:bench-stack-{os.getpid()}-{rate}", record=True)
                for label, transport in (("in_process", "in_process"), ("full", "socket")):
                    attempt(f"{rate}/{label}", probed[rate], rate=rate, transport=transport, bus="socket:",
                            record=True, probe=True, duration=PROBE_DURATION[rate])
        profile = profile_dir / "controller.prof"
        prof_run: dict[str, dict] = {}
        attempt("controller_profile", prof_run, rate="100hz", transport="socket", bus="socket:", record=True,
                duration=PROFILE_DURATION, env={"DDMR_HIL_PROFILE_CONTROLLER": str(profile)})

        commands = _command_runs(failures)
        figs = _throughput_figures(runs)
        figs += _pinning_figures(runs)
        figs += _shm_figures(runs)
        figs += _command_figures(commands)
        breakdowns: dict[str, dict[str, dict]] = {}
        for rate in RATES:
            f, breakdowns[rate] = _cost_figures(rate, runs, probed[rate])
            figs += f
        if prof_run.get("controller_profile", {}).get("ok") and profile.exists():
            figs += _controller_profile_figures(profile, prof_run["controller_profile"]["steps"])
        figs += _memory_figures(runs)
        figs += _framework_figures(runs, breakdowns)
        figs += _command_goal(commands)
        figs += _goal_figures(runs, breakdowns)
        try:
            figs += _paper_figure()
        except Exception as e:
            failures.append(f"paper --quick: {e}")
    finally:
        shutil.rmtree(profile_dir, ignore_errors=True)
    figs.append({"name": "stack.failed_runs", "value": float(len(failures)), "unit": "runs",
                 "what": "runs that failed (their figures are missing)" + (": " + "; ".join(failures) if failures
                                                                            else ": none")})
    return figs


if __name__ == "__main__":
    for f in run():
        ratio = f"  [{f['baseline']}]" if "baseline" in f else ""
        print(f"{f['name']:52s} {f['value']:12.4g} {f['unit']:8s} {f['what']}{ratio}")
