"""Resume: DIR/ledger.jsonl (what is done), the ledger lines of the current definition, the kept logs."""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Mapping

if TYPE_CHECKING:
    from .sampling import Sample
    from .spec import SweepSpec


class Ledger:
    """DIR/ledger.jsonl: one JSON line per finished run, appended and flushed as it finishes."""

    def __init__(self, path: Path):
        self.path = path

    def read(self) -> list[dict]:
        if not self.path.exists():
            return []
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):
            # a line cut by an interruption: drop it so the next line starts clean
            cut = data.rfind(b"\n") + 1
            with open(self.path, "r+b") as f:
                f.truncate(cut)
            data = data[:cut]
        rows = []
        for n, line in enumerate(data.splitlines(), 1):
            if not line.strip():
                continue
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as e:
                from .spec import SweepError

                raise SweepError(self.path, f"line {n}", line[:80].decode(errors="replace"),
                                 f"not a ledger line ({e.msg}); move the file away to start over") from None
        return rows

    def append(self, row: Mapping[str, Any]) -> None:
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(json.dumps(row, allow_nan=False, default=json_default) + "\n")
            f.flush()
            os.fsync(f.fileno())


def json_default(v: Any) -> Any:
    if hasattr(v, "item"):  # numpy scalars
        return v.item()
    raise TypeError(f"not JSON serialisable: {v!r}")


def _rank_value(row: Mapping[str, Any], rank_by: str) -> float:
    v = row.get("metrics", {}).get(rank_by)
    return float(v) if isinstance(v, (int, float)) and math.isfinite(v) else -math.inf


class KeptLogs:
    """Keeps the MCAPs of the keep_worst worst ok runs per controller (and of failed runs)."""

    def __init__(self, out_dir: Path, spec: "SweepSpec", keep_all: bool):
        self.out_dir, self.spec, self.keep_all = out_dir, spec, keep_all
        self.ok: dict[str, dict[str, float]] = {c: {} for c in spec.controllers}  # controller -> id -> rank

    def path(self, sample_id: str, controller: str) -> Path:
        return self.out_dir / "samples" / sample_id / controller / "run.mcap"

    def add(self, row: Mapping[str, Any]) -> None:
        if row["status"] != "ok" or row["controller"] not in self.ok:
            return
        self.ok[row["controller"]][row["id"]] = _rank_value(row, self.spec.rank_by)
        self.prune(row["controller"])

    def worst(self, controller: str) -> list[str]:
        ranks = self.ok[controller]
        return sorted(ranks, key=lambda i: (-ranks[i], i))[:self.spec.keep_worst]

    def prune(self, controller: str) -> None:
        if self.keep_all or len(self.ok[controller]) <= self.spec.keep_worst:
            return
        keep = set(self.worst(controller))
        for sid in self.ok[controller]:
            if sid not in keep:
                log = self.path(sid, controller)
                log.unlink(missing_ok=True)
                try:
                    log.parent.rmdir()
                except OSError:  # not empty (a re-run's files), or already gone
                    pass



def current_rows(rows: Iterable[dict], by_id: "Mapping[str, Sample]", spec: "SweepSpec") -> tuple[dict, int]:
    """The last ledger line of each run whose sample and settings are those of this definition."""
    current: dict[tuple[str, str], dict] = {}
    stale = 0
    for r in rows:
        s = by_id.get(r.get("id"))
        if (s is None or r.get("sha256") != s.sha256 or r.get("transient_s") != spec.transient_s
                or r.get("controller") not in spec.controllers):
            stale += 1
            continue
        current[(r["id"], r["controller"])] = r
    return current, stale

