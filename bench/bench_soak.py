"""Soak: a long real-time run with a CAN logger and a ground station attached.

`ddmr-hil run scenarios/circle.toml --mode realtime` at 100 Hz for
DDMR_BENCH_SOAK_S seconds of sim time (default 1800: 30 minutes of wall time),
on a named `socket:` channel that `python -m can.logger` listens to, with the
controller's MAVLink link going to a ground station in this process (pymavlink
on udpin, counting what arrives). Figures:

- frames lost to the passive listener: per frame id, frames in the run's own
  /can/raw less frames in the logger's capture (must be 0: the bus is lossless);
- missed deadlines and step lateness (metrics.json `realtime`, hil/pacing.py);
- resident memory (VmRSS) of the runner and the controller process 10 s into
  the run and just before its end (a leak shows as growth);
- the ground station's message count.

Not in `make test`: it takes the whole soak time by design.
"""
from __future__ import annotations

import collections
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from bench._common import ROOT, free_port

SOAK_S = float(os.environ.get("DDMR_BENCH_SOAK_S", "1800"))


def _rss_mib(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return float(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _children(pid: int) -> list[int]:
    kids: list[int] = []
    for task in Path(f"/proc/{pid}/task").glob("*/children"):
        try:
            kids += [int(x) for x in task.read_text().split()]
        except OSError:
            pass
    return kids


def _controller_pid(runner: int) -> int | None:
    for kid in _children(runner):
        try:
            cmd = Path(f"/proc/{kid}/cmdline").read_bytes()
        except OSError:
            continue
        if b"controller" in cmd:
            return kid
    return None


class _GroundStation(threading.Thread):
    """A pymavlink ground station on udpin: counts the messages the controller sends it."""

    def __init__(self, port: int):
        super().__init__(daemon=True)
        from pymavlink import mavutil

        self.link = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
        self.counts: collections.Counter[str] = collections.Counter()
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            msg = self.link.recv_match(blocking=True, timeout=0.5)
            if msg is not None:
                self.counts[msg.get_type()] += 1


def soak(duration_s: float) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="bench_soak_"))
    channel = f"soak-{os.getpid()}"
    capture = tmp / "capture.asc"
    out = tmp / "run"
    port = free_port()
    gcs = _GroundStation(port)
    gcs.start()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    logger = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "ddmr_socket", "-c", channel,
                               "-f", str(capture)], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    try:
        if not logger.stdout.readline().startswith("Connected"):
            raise RuntimeError(f"can.logger did not connect: {logger.stderr.read()[-500:]}")
        runner = subprocess.Popen([sys.executable, "-m", "hil.cli", "run", "scenarios/circle.toml",
                                   "--mode", "realtime", "--duration", str(duration_s), "--bus",
                                   f"socket:{channel}", "--gcs", f"udpout:127.0.0.1:{port}", "--out", str(out)],
                                  cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        t0 = time.monotonic()
        start_rss: dict[str, float | None] = {}
        last_rss: dict[str, float | None] = {}
        while runner.poll() is None:
            time.sleep(1.0)
            ctrl = _controller_pid(runner.pid)
            sample = {"runner": _rss_mib(runner.pid), "controller": _rss_mib(ctrl) if ctrl else None}
            if not start_rss and time.monotonic() - t0 >= 10.0 and sample["controller"]:
                start_rss = sample
            if all(v is not None for v in sample.values()):
                last_rss = sample
        err = runner.stderr.read()
        if runner.returncode != 0:
            raise RuntimeError(f"soak run exited {runner.returncode}: {err[-500:]}")
        wall = time.monotonic() - t0
    finally:
        logger.send_signal(signal.SIGINT)
        try:
            logger.wait(timeout=60)
        except subprocess.TimeoutExpired:
            logger.kill()
        gcs.stop.set()
        gcs.join(timeout=5)

    import can

    from logs.reader import load_run
    from logs.topics import CAN_RAW

    run = load_run(out / "run.mcap")
    raw = run.table(CAN_RAW)
    in_log = collections.Counter(int(i) for i in raw["arbitration_id"])
    seen = collections.Counter(m.arbitration_id for m in can.ASCReader(str(capture)))
    lost = sum(max(0, n - seen.get(fid, 0)) for fid, n in in_log.items())
    metrics = json.loads((out / "metrics.json").read_text())
    rt = next(iter(metrics["runs"].values()))["realtime"] or {}
    return {"duration_s": duration_s, "wall_s": wall, "frames_in_log": sum(in_log.values()),
            "frames_seen_by_logger": sum(seen.values()), "frames_lost": lost, "realtime": rt,
            "rss_start": start_rss, "rss_end": last_rss, "gcs_messages": sum(gcs.counts.values()),
            "gcs_heartbeats": gcs.counts.get("HEARTBEAT", 0), "out": str(out)}


def run() -> list[dict]:
    r = soak(SOAK_S)
    what = f"real-time circle at 100 Hz, {r['duration_s']:g} s of sim time, can.logger and a ground station attached"
    figs = [
        {"name": "soak.frames_lost", "value": r["frames_lost"], "unit": "frames",
         "what": f"{what}: frames of /can/raw the passive can.logger did not see (of {r['frames_in_log']})"},
        {"name": "soak.missed_deadlines", "value": r["realtime"].get("missed_deadlines", -1), "unit": "steps",
         "what": f"{what}: steps that went out a whole period late or more"},
        {"name": "soak.lateness_p999_ms", "value": 1e3 * (r["realtime"].get("lateness_p999_s") or 0.0), "unit": "ms",
         "what": f"{what}: 99.9th percentile of step lateness"},
        {"name": "soak.lateness_max_ms", "value": 1e3 * (r["realtime"].get("lateness_max_s") or 0.0), "unit": "ms",
         "what": f"{what}: largest step lateness"},
        {"name": "soak.gcs_messages", "value": r["gcs_messages"], "unit": "messages",
         "what": f"{what}: MAVLink messages the ground station received ({r['gcs_heartbeats']} HEARTBEAT)"},
    ]
    for proc in ("runner", "controller"):
        for when in ("start", "end"):
            v = (r[f"rss_{when}"] or {}).get(proc)
            figs.append({"name": f"soak.rss_{proc}_{when}_mib", "value": v if v is not None else -1.0, "unit": "MiB",
                         "what": f"{what}: VmRSS of the {proc} " + ("10 s in" if when == "start" else "at the end"),
                         **({"baseline": f"soak.rss_{proc}_start_mib"} if when == "end" else {})})
    return figs


if __name__ == "__main__":
    for f in run():
        print(f"{f['name']:34s} {f['value']:>12.4g} {f['unit']:8s} {f['what']}")
