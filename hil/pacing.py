"""Step lateness in real time: when each step went out against the wall-clock schedule.

Step k of a real-time run is due at ``wall0 + k * period / speed``. Its lateness is
how much later the sim side actually starts sending it (measured with
time.monotonic() just before the send, so it includes the sim side's own work for
the step: drives, FMU, encoding). A step whose lateness reaches a whole period
(scaled by ``speed``) has missed its deadline: its slot was over before it began.

Kept as an array of doubles (8 bytes a step), summarised once at the end of the
run into /run/summary; exact percentiles, no sketch.
"""
from __future__ import annotations

from array import array

import numpy as np

__all__ = ["Lateness"]


class Lateness:
    def __init__(self, wall0: float, slot_s: float):
        self.wall0 = wall0
        self.slot_s = slot_s  # control period / speed: the wall time one step may take
        self._late = array("d")

    def mark(self, k: int, now: float) -> None:
        """Step k goes out at monotonic time ``now``."""
        self._late.append(now - (self.wall0 + k * self.slot_s))

    def summary(self) -> dict[str, float | int]:
        """Percentiles (s), max (s), missed deadlines and steps measured: the /run/summary fields."""
        late = np.frombuffer(self._late, dtype=np.float64) if len(self._late) else np.zeros(0)
        if not late.size:
            return {"lateness_steps": 0, "missed_deadlines": 0}
        p50, p99, p999 = np.percentile(late, [50.0, 99.0, 99.9])
        return {"lateness_steps": int(late.size), "lateness_p50_s": float(p50), "lateness_p99_s": float(p99),
                "lateness_p999_s": float(p999), "lateness_max_s": float(late.max()),
                "missed_deadlines": int(np.count_nonzero(late >= self.slot_s)),
                "deadline_slot_s": float(self.slot_s)}
