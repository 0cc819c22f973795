"""Concrete samples of a sweep: the grid cells times the random draws (common random numbers)."""
from __future__ import annotations

import hashlib
import itertools
import tomllib
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Mapping

if TYPE_CHECKING:
    from .spec import SweepSpec


@dataclass(frozen=True)
class Sample:
    id: str
    inputs: Mapping[str, Any]
    text: str  # the concrete scenario TOML

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.text.encode()).hexdigest()


def sample_data(spec: "SweepSpec", inputs: Mapping[str, Any], sample_id: str) -> dict[str, Any]:
    data = tomllib.loads(spec.base_text)
    for key, value in itertools.chain(spec.fixed.items(), inputs.items()):
        section, name = key.split(".")
        table = data.setdefault(section, {})
        table[name] = value
    data.setdefault("run", {})["mode"] = "lockstep"
    meta = data.setdefault("scenario", {})
    meta["name"] = f"{spec.name}-{sample_id}"
    return data


def make_samples(spec: "SweepSpec") -> list[Sample]:
    """Every sample of the sweep, in order: grid cells outer, random draws inner."""
    import tomli_w

    grid_qs = [q for q in spec.quantities if not q.is_random]
    draws = {q.key: q.draw(spec.seed, spec.samples) for q in spec.quantities if q.is_random}
    cells = list(itertools.product(*(q.params["values"] for q in grid_qs)))
    total = len(cells) * spec.samples
    width = max(4, len(str(total - 1)))
    out = []
    for c, cell in enumerate(cells):
        grid_values = dict(zip((q.key for q in grid_qs), cell))
        for j in range(spec.samples):
            sid = f"{c * spec.samples + j:0{width}d}"
            inputs = {q.key: grid_values[q.key] if not q.is_random else draws[q.key][j] for q in spec.quantities}
            header = (f"# Sample {sid} of sweep {spec.name!r} (seed {spec.seed}): "
                      + ", ".join(f"{k} = {v!r}" for k, v in inputs.items()) + "\n"
                      "# Re-run over the full stack: ddmr-hil run THIS_FILE --controller NAME\n\n")
            text = header + tomli_w.dumps(sample_data(spec, inputs, sid))
            out.append(Sample(sid, inputs, text))
    return out


