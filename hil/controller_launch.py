"""The controller process, spawned: ``python -m hil.controller_process`` with a telemetry pipe.

Kept light (no recorder, FMU or MAVLink imports) so that ``ddmr-hil run`` can
spawn the controller as soon as its scenario is loaded: the controller's
start-up (interpreter, imports, bus join: ~0.4 s) then overlaps the runner's
own imports and set-up instead of following them (:class:`EarlyController`,
which the runner's ProcessTransport adopts). A restart fault spawns again
through :func:`spawn_controller`.
"""
from __future__ import annotations

import os
import subprocess
import sys
import uuid
from pathlib import Path

from hil.outdir import OutDirLock, lock_out_dir
from hil.scenario import DEFAULT_BUS, Scenario

TIMING_ENV = "DDMR_HIL_TIMING_FILE"  # if set: the run's start-up and loop events, "event unix_time" lines


def mark(event: str) -> None:
    """One line "event unix_time" to $DDMR_HIL_TIMING_FILE (the bench's start-up and exit
    measure of the whole command); nothing when the variable is unset."""
    path = os.environ.get(TIMING_ENV)
    if path:
        import time

        with open(path, "a") as f:
            f.write(f"{event} {time.time():.6f}\n")


def resolve_bus(spec: str) -> str:
    """The default bus gets a fresh channel per run, so parallel runs never meet."""
    if spec == DEFAULT_BUS:
        return f"socket:ddmr-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    return spec


def open_sim_bus(spec: str):
    """The sim side's node on the bus; the sim role is exclusive on a channel (a second plant is
    refused: ChannelBusyError). On the default bus this starts the channel's broker."""
    from hil.canbus.spec import open_bus

    return open_bus(spec, node_name="sim", claim=True)


def spawn_controller(scenario_path: Path, bus_spec: str, gcs: str | None) -> tuple[subprocess.Popen, int]:
    """The controller process (not waited for) and the read end of its telemetry pipe (non-blocking)."""
    r, w = os.pipe()
    # DDMR_HIL_PROFILE_CONTROLLER=FILE runs the controller process under cProfile
    profile = os.environ.get("DDMR_HIL_PROFILE_CONTROLLER")
    cmd = [sys.executable, *(["-m", "cProfile", "-o", profile] if profile else []), "-m", "hil.controller_process",
           "--scenario", str(scenario_path), "--bus", bus_spec, "--pose", "udpin:127.0.0.1:0",
           "--gcs", gcs or "none", "--arm", "--telemetry-fd", str(w)]
    try:
        proc = subprocess.Popen(cmd, pass_fds=(w,), stdin=subprocess.DEVNULL, stderr=subprocess.PIPE)
    except BaseException:
        os.close(r)
        raise
    finally:
        os.close(w)
    os.set_blocking(r, False)  # the runner reads what is there, and waits in select only if nothing is
    return proc, r


class EarlyController:
    """A run's controller process, spawned before the runner is imported: the out folder locked,
    its scenario.toml written, the bus opened as the sim, the process started. The runner takes
    it over (``take``); whatever it has not taken, ``close`` ends."""

    def __init__(self, scenario: Scenario, out: Path, gcs: str | None):
        self.lock: OutDirLock | None = lock_out_dir(out)
        self.bus = None
        self.proc: subprocess.Popen | None = None
        self.tele_fd: int | None = None
        try:
            self.bus_spec = resolve_bus(scenario.bus)
            self.mode = scenario.mode
            self.scenario_path = Path(out) / "scenario.toml"
            self.scenario_path.write_text(scenario.text)
            self.bus = open_sim_bus(self.bus_spec)
            self.proc, self.tele_fd = spawn_controller(self.scenario_path, self.bus_spec, gcs)
            mark("controller_spawned")
            self.gcs = gcs
        except BaseException:
            self.close()
            raise

    def take(self) -> tuple:
        """(bus, process, telemetry fd), now the caller's to close."""
        got = (self.bus, self.proc, self.tele_fd)
        self.bus = self.proc = self.tele_fd = None
        return got

    def take_lock(self) -> OutDirLock | None:
        lock, self.lock = self.lock, None
        return lock

    def close(self) -> None:
        if self.proc is not None:
            self.proc.kill()
            self.proc.wait()
            if self.proc.stderr:
                self.proc.stderr.close()
            self.proc = None
        if self.tele_fd is not None:
            os.close(self.tele_fd)
            self.tele_fd = None
        if self.bus is not None:
            self.bus.shutdown()
            self.bus = None
        if self.lock is not None:
            self.lock.release()
            self.lock = None
