"""Declared schemas: one machinery for every table a user writes.

A :class:`Param` declares one key (name, type, default, range, unit,
description), as ros2_control's generate_parameter_library does; a
:class:`Section` is a table of them (``[run]``, ``[[faults.frames]]``,
``[sweep]``, ...). :func:`validate` checks a mapping against a list of Params
and returns it with the defaults filled in; every problem goes to
``err(key, value, reason)``, which the caller turns into its own error type
(``SettingsError`` for the controller's settings, ``ScenarioError``,
``SweepError``, ``TuneError`` for files), so one machinery gives every file
the same messages: an unknown key (with "did you mean"), a wrong type, a
value out of range, a required key missing. :func:`markdown_table` gives
the documentation table of the same declarations, so the docs cannot drift.

It lives in ``controller`` because ``hil`` already imports ``controller``
(and not the reverse): the controller's settings and the files ``hil`` reads
share it without a new edge between blocks. It imports the standard library only.
"""
from __future__ import annotations

import difflib
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

ErrorFactory = Callable[[str, Any, str], Exception]

POINTS = "points"  # type tag: a list of (x, y) pairs
ANY = "any"  # type tag: any TOML value, checked by whoever uses it (a scenario key a sweep sets)


class _Required:
    def __repr__(self) -> str:
        return "REQUIRED"


REQUIRED: Any = _Required()  # the default of a key that must be given


def _settings_error(key: str, value: Any, reason: str) -> Exception:
    from .errors import SettingsError

    return SettingsError(key, value, reason)


@dataclass(frozen=True)
class Param:
    """One declared key.

    ``type`` is float, int, bool, str, list (of ``item``), :data:`POINTS`,
    :data:`ANY` or a :class:`Section` (a nested table; with ``type=list`` and
    ``item`` a Section, an array of tables). ``rule(value)`` returns a reason
    when a well-typed value is still refused (a bus spec that does not parse).
    """

    name: str
    type: Any
    default: Any = REQUIRED
    description: str = ""
    unit: str = ""
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple[Any, ...] | None = None  # of the value, or of each item of a list
    tunable: bool = False  # live-tunable through get_param/set_param
    length: int | None = None  # for list-valued floats (e.g. a 2-vector)
    item: Any = None  # the type of a list's items (float, str, a Section, ...)
    min_items: int = 0
    rule: Callable[[Any], str | None] | None = None  # checked before the range: its reason is the more precise
    finite: bool = True  # False: inf is a value (a fault's stop), NaN still is not
    missing: str = ""  # why a REQUIRED key is needed, for its "missing: ..." message
    doc_default: str | None = None  # the default as the docs say it ("the file's stem")

    @property
    def required(self) -> bool:
        return self.default is REQUIRED

    # -- text ----------------------------------------------------------------------------------

    def type_text(self) -> str:
        t = self.type
        if isinstance(t, Section):
            return "table"
        if t is dict:
            return f"table of {_type_name(self.item)}" if self.item is not None else "table"
        if t is list:
            if isinstance(self.item, Section):
                return "array of tables"
            return f"list of {_type_name(self.item)}" if self.item is not None else "list"
        if self.length is not None:
            return f"list[{_type_name(t)}, {self.length}]"
        return _type_name(t)

    def range_text(self) -> str:
        if self.choices is not None:
            return "one of " + ", ".join(str(c) for c in self.choices)
        if self.type is bool:
            return "true/false"
        if self.type is POINTS:
            return "list of [x, y], at least 2"
        if self.type is list:
            return f"at least {self.min_items} item{'s' if self.min_items > 1 else ''}" if self.min_items else ""
        if self.type not in (float, int):
            return ""
        lo, hi = self.lo, self.hi
        if lo is None and hi is None:
            return "finite" if self.finite and self.type is float else ""
        if hi is None:
            return f"{'>' if self.lo_open else '>='} {lo:g}"
        if lo is None:
            return f"{'<' if self.hi_open else '<='} {hi:g}"
        return f"{'(' if self.lo_open else '['}{lo:g}, {hi:g}{')' if self.hi_open else ']'}"

    def default_text(self) -> str:
        if self.doc_default is not None:
            return self.doc_default
        if self.required:
            return "required"
        d = self.default
        if isinstance(self.type, Section) or (self.type is list and isinstance(self.item, Section)):
            return ""
        if isinstance(d, bool):
            return "true" if d else "false"
        if isinstance(d, float):
            return "inf" if math.isinf(d) else f"{d:g}"
        if isinstance(d, str):
            return f'"{d}"'
        if isinstance(d, (list, tuple)):
            return "[" + ", ".join(_value_text(v) for v in d) + "]"
        return str(d)

    # -- validation ----------------------------------------------------------------------------

    def validate(self, value: Any) -> Any:
        """The value in its canonical type, or SettingsError (a controller setting's own check)."""
        return self.check(value, self.name, _settings_error)

    def check(self, value: Any, key: str, err: ErrorFactory) -> Any:
        """The value in its canonical type; a bad one raises ``err(key, value, reason)``."""
        out = self._typed(value, key, err)
        if self.rule is not None:
            reason = self.rule(out)
            if reason:
                raise err(key, value, reason)
        if self.type in (float, int) and self.length is None:
            self._range(out, key, err)
        return out

    def _typed(self, value: Any, key: str, err: ErrorFactory) -> Any:
        t = self.type
        if t is ANY:
            return value
        if isinstance(t, Section):
            return t.validate(value, err, key)
        if t is bool:
            if not isinstance(value, bool):
                raise err(key, value, "must be true or false")
            return value
        if t is str:
            if not isinstance(value, str):
                raise err(key, value, "must be a string")
            self._choice(value, key, err)
            return value
        if t is POINTS:
            return self._points(value, key, err)
        if t is list:
            return self._list(value, key, err)
        if t is dict:
            if not isinstance(value, Mapping):
                raise err(key, value, "must be a table")
            item = Param(self.name, self.item if self.item is not None else ANY)
            return {k: item.check(v, f"{key}.{k}", err) for k, v in value.items()}
        if self.length is not None:
            if isinstance(value, (str, bytes)) or not isinstance(value, Sequence) or len(value) != self.length:
                raise err(key, value, f"must be a list of {self.length} numbers")
            return tuple(self._range(self._number(v, key, err), key, err) for v in value)
        return self._number(value, key, err)

    def _choice(self, value: Any, key: str, err: ErrorFactory) -> None:
        if self.choices is not None and value not in self.choices:
            raise err(key, value, "must be " + self.range_text())

    def _list(self, value: Any, key: str, err: ErrorFactory) -> list[Any]:
        item = self.item
        if not isinstance(value, list):
            what = f"an array of tables ([[{key}]])" if isinstance(item, Section) else "a list"
            raise err(key, value, f"must be {what}")
        if len(value) < self.min_items:
            raise err(key, value, "must be a non-empty list" if self.min_items == 1
                      else f"must have at least {self.min_items} items")
        if isinstance(item, Section):
            return [item.validate(v, err, f"{key}[{i}]") for i, v in enumerate(value)]
        out = []
        for v in value:
            if item is not None:
                v = Param(self.name, item)._typed(v, key, err)
            if self.choices is not None and v not in self.choices:
                raise err(key, v, "must be " + self.range_text())
            out.append(v)
        return out

    def _points(self, value: Any, key: str, err: ErrorFactory) -> tuple[tuple[float, float], ...]:
        try:
            pts = tuple((float(p[0]), float(p[1])) for p in value)
            ok = all(len(p) == 2 for p in value)
        except (TypeError, ValueError, IndexError):
            raise err(key, value, "must be a list of [x, y] pairs") from None
        if not ok or len(pts) < 2:
            raise err(key, value, "must be a list of at least 2 [x, y] pairs")
        if not all(math.isfinite(c) for p in pts for c in p):
            raise err(key, value, "coordinates must be finite")
        return pts

    def _number(self, value: Any, key: str, err: ErrorFactory) -> Any:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise err(key, value, "must be a number")
        if self.type is int:
            # TOML tells 2 from 2.0: a count given as a float is a mistake, as in every file's int keys
            if not isinstance(value, int):
                raise err(key, value, "must be a whole number")
        elif math.isnan(value) or (self.finite and not math.isfinite(value)):
            raise err(key, value, "must be a finite number" if self.finite else "must be a number")
        else:
            value = float(value)
        self._choice(value, key, err)
        return value

    def _range(self, value: Any, key: str, err: ErrorFactory) -> Any:
        if (self.lo is not None and (value < self.lo or (self.lo_open and value == self.lo))) or \
                (self.hi is not None and (value > self.hi or (self.hi_open and value == self.hi))):
            rng = self.range_text()
            raise err(key, value, f"must be {rng}" if self.lo is None or self.hi is None else f"must be in {rng}")
        return value


def _type_name(t: Any) -> str:
    if t is None:
        return "any"
    if isinstance(t, Section):
        return "table"
    if isinstance(t, str):  # POINTS, ANY
        return t
    return {float: "float", int: "int", bool: "bool", str: "string"}.get(t, getattr(t, "__name__", str(t)))


def _value_text(v: Any) -> str:
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value_text(x) for x in v) + "]"
    if isinstance(v, float):
        return f"{v:g}"
    return str(v).lower() if isinstance(v, bool) else str(v)


def unknown_key_reason(key: str, known: Sequence[str], noun: str = "key") -> str:
    """"unknown key; did you mean 'duration'? known: ..." (the suggestion when one is close)."""
    close = difflib.get_close_matches(key, list(known), n=1, cutoff=0.6)
    hint = f"; did you mean {close[0]!r}?" if close else ";"
    return f"unknown {noun}{hint} known: {', '.join(known)}"


def validate(params: Sequence[Param], mapping: Any, err: ErrorFactory, prefix: str = "", *,
             noun: str = "key", table: str | None = None) -> dict[str, Any]:
    """``mapping`` checked against ``params``, with the defaults of the keys not given filled in.

    Keys in messages are ``prefix.name``; ``table`` names the table itself when it is not a
    mapping (default: the prefix).
    """
    where = table if table is not None else (prefix or "<table>")
    if not isinstance(mapping, Mapping):
        raise err(where, mapping, "must be a table")
    known = {p.name: p for p in params}
    dot = f"{prefix}." if prefix else ""
    out: dict[str, Any] = {}
    for k, v in mapping.items():
        p = known.get(k)
        if p is None:
            raise err(f"{dot}{k}", v, unknown_key_reason(str(k), list(known), noun))
        out[k] = p.check(v, f"{dot}{k}", err)
    for p in params:
        if p.name in out:
            continue
        if p.required:
            raise err(f"{dot}{p.name}", None, f"missing: {p.missing}" if p.missing else "missing")
        out[p.name] = _fresh(p.default)
    return out


def _fresh(default: Any) -> Any:
    return list(default) if isinstance(default, list) else dict(default) if isinstance(default, dict) else default


@dataclass(frozen=True)
class Section:
    """A table of a file: its keys, what it is for, and checks across its keys.

    ``checks`` are called as ``check(values, err, prefix)`` on the validated table
    (``control_period`` longer than ``duration``, ``stop`` before ``start``).
    """

    name: str
    params: tuple[Param, ...]
    doc: str = ""
    checks: tuple[Callable[[dict[str, Any], ErrorFactory, str], None], ...] = field(default=())
    noun: str = "key"  # "unknown key; ..." in messages ("key for uniform")

    def __post_init__(self) -> None:
        names = [p.name for p in self.params]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"section {self.name}: keys declared twice: {sorted(dup)}")

    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.params)

    def param(self, name: str) -> Param:
        return next(p for p in self.params if p.name == name)

    def defaults(self) -> dict[str, Any]:
        return {p.name: _fresh(p.default) for p in self.params if not p.required}

    def validate(self, mapping: Any, err: ErrorFactory, prefix: str | None = None) -> dict[str, Any]:
        prefix = self.name if prefix is None else prefix
        values = validate(self.params, mapping, err, prefix, noun=self.noun)
        for check in self.checks:
            check(values, err, f"{prefix}." if prefix else "")
        return values

    def describe(self) -> list[dict[str, Any]]:
        return describe(self.params)


def describe(params: Sequence[Param]) -> list[dict[str, Any]]:
    """One row per key: name, type, default, range, unit, tunable, description."""
    return [{"name": p.name, "type": p.type_text(), "default": p.default, "default_text": p.default_text(),
             "range": p.range_text(), "unit": p.unit, "tunable": p.tunable, "description": p.description}
            for p in params]


def _cell(text: Any) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def markdown_table(params: Sequence[Param], *, tunable_column: bool = False) -> str:
    """The documentation table of ``params`` (GitHub markdown), one row per key."""
    head = ["key", "type", "default", "range", "unit"] + (["tunable"] if tunable_column else []) + ["meaning"]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for p in params:
        cells = [f"`{p.name}`", p.type_text(), p.default_text(), p.range_text(), p.unit]
        if tunable_column:
            cells.append("yes" if p.tunable else "")
        cells.append(p.description)
        lines.append("| " + " | ".join(_cell(c) for c in cells) + " |")
    return "\n".join(lines) + "\n"
