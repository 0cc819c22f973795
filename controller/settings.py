"""Declared, validated settings (ros2_controllers style).

Every setting is declared once, as a :class:`~controller.params.Param` with
type, default, range and description (the declared-schema machinery every
file of the project shares, controller.params); a :class:`Schema` is a list
of them plus cross-field checks.
``Schema.parse(mapping)`` turns a plain dict (the scenario TOML's
``[controller]`` table) into a frozen :class:`Settings`, raising
:class:`~controller.errors.SettingsError` naming the setting and the value for
unknown keys, wrong types, non-finite numbers and values out of range.
``Schema.describe()`` and ``Schema.markdown()`` give the table the
documentation (docs/settings.md) is generated from.

The schemas of the four controllers are built here from shared groups
(plant, outer loop, adaptive inner loop, super-twisting, fractional, PI), so a
setting shared by several controllers is still written down once.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator, Mapping

from .errors import SettingsError
from .model import det, plant_matrices
from .params import POINTS, Param, describe as describe_params, markdown_table, validate

__all__ = ["POINTS", "Param", "SCHEMAS", "Schema", "Settings", "check_plant", "describe"]


class Settings(Mapping[str, Any]):
    """Frozen, validated values of one schema; read as ``s["k1"]`` or ``s.k1``."""

    def __init__(self, schema: "Schema", values: dict[str, Any]):
        object.__setattr__(self, "_schema", schema)
        object.__setattr__(self, "_values", dict(values))
        # s.k1 is read many times a control step: each value is also a plain instance
        # attribute (no __getattr__ call), except names the class itself has (keys, get...)
        d = self.__dict__
        for k, v in values.items():
            if isinstance(k, str) and not hasattr(Settings, k) and k not in d:
                d[k] = v

    def __getitem__(self, key: str) -> Any:
        return self._values[key]

    def __getattr__(self, key: str) -> Any:
        try:
            return self._values[key]
        except KeyError:
            raise AttributeError(key) from None

    def __setattr__(self, key: str, value: Any) -> None:
        raise AttributeError("Settings are frozen; use replace()")

    def __iter__(self) -> Iterator[str]:
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    def __repr__(self) -> str:
        return f"Settings({self._schema.name}, {self._values!r})"

    @property
    def schema(self) -> "Schema":
        return self._schema

    def replace(self, **changes: Any) -> "Settings":
        """A new Settings with some values changed, validated like parse()."""
        merged = dict(self._values)
        merged.update(changes)
        return self._schema.parse(merged)

    def as_dict(self) -> dict[str, Any]:
        return dict(self._values)


@dataclass(frozen=True)
class Schema:
    """A named list of Params plus cross-field checks (each raises SettingsError)."""

    name: str
    params: tuple[Param, ...]
    checks: tuple[Callable[[dict[str, Any]], None], ...] = field(default=())

    def __post_init__(self) -> None:
        names = [p.name for p in self.params]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"schema {self.name}: settings declared twice: {sorted(dup)}")

    def param(self, name: str) -> Param:
        for p in self.params:
            if p.name == name:
                return p
        raise SettingsError(name, None, f"unknown setting for {self.name}; known: {', '.join(self.names())}")

    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.params)

    def tunable(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.params if p.tunable)

    def defaults(self) -> dict[str, Any]:
        return {p.name: p.default for p in self.params}

    def parse(self, mapping: Mapping[str, Any] | None) -> Settings:
        mapping = {} if mapping is None else mapping
        if not isinstance(mapping, Mapping):
            raise SettingsError("<settings>", mapping, "must be a table (mapping of setting names to values)")
        # The scenario's [controller] table may carry the controller's own name.
        if "name" in mapping and "name" not in self.names():
            if mapping["name"] != self.name:
                raise SettingsError("name", mapping["name"], f"this table configures {self.name!r}")
            mapping = {k: v for k, v in mapping.items() if k != "name"}
        values = validate(self.params, mapping, SettingsError, noun=f"setting for {self.name}")
        for check in self.checks:
            check(values)
        return Settings(self, values)

    def describe(self) -> list[dict[str, Any]]:
        """One row per setting: name, type, default, range, unit, tunable, description."""
        return describe_params(self.params)

    def markdown(self) -> str:
        """The settings table of the docs, generated from the declarations."""
        return markdown_table(self.params, tunable_column=True)


# ---------------------------------------------------------------- groups

PLANT = (
    Param("m", float, 9.0, "robot mass (paper Table 2)", "kg", lo=0.0, lo_open=True),
    Param("J_z", float, 0.35, "yaw moment of inertia (Table 2)", "kg m^2", lo=0.0, lo_open=True),
    Param("I_w", float, 0.001, "wheel moment of inertia (Table 2)", "kg m^2", lo=0.0),
    Param("r", float, 0.095, "wheel radius (Table 2)", "m", lo=0.0, lo_open=True),
    Param("L", float, 0.330, "track width, d = L/2 (Table 2, errata 2)", "m", lo=0.0, lo_open=True),
    Param("a0", float, 0.10, "distance of the controlled point ahead of the axle (Table 2)", "m",
          lo=0.0, lo_open=True),
    Param("c_r", float, 1.0, "linear viscous friction (project default, not in the paper)", "N s/m", lo=0.0),
    Param("c_w", float, 0.1, "angular viscous friction (project default)", "N m s/rad", lo=0.0),
    Param("model_scale", float, 0.8,
          "the controller's model is model_scale x the K_A, K_B of the plant values above "
          "(adaptive estimates start there; PI uses it as its nominal K_B)", lo=0.0, lo_open=True),
)

OUTER = (
    Param("tau_max", float, 5.0, "wheel torque limit, each wheel", "N m", lo=0.0, lo_open=True),
    Param("k_x", float, 1.0, "kinematic gain K_p[0,0] (eq. 3.2)", "1/s", lo=0.0, lo_open=True, tunable=True),
    Param("k_y", float, 1.0, "kinematic gain K_p[1,1] (eq. 3.2)", "1/s", lo=0.0, lo_open=True, tunable=True),
    Param("dvref_method", str, "backward",
          "how dv_ref/dt is obtained (errata 9): 'backward' = backward difference of v_ref over one "
          "control period (zero at the first step), optionally low-pass filtered; 'model' = analytic "
          "derivative of eq. 3.2 using the reference's own dp, ddp and the measured (v, w)",
          choices=("backward", "model")),
    Param("dvref_filter_tau", float, 0.0,
          "time constant of the first-order low-pass on the backward difference (0 = unfiltered)", "s", lo=0.0),
)

ADAPTIVE = (
    Param("K_v", float, 5.0, "K[0,0], linear term -K s of eq. 4.12 (project default)", "1/s",
          lo=0.0, tunable=True),
    Param("K_w", float, 5.0, "K[1,1] of eq. 4.12 (project default)", "1/s", lo=0.0, tunable=True),
    Param("k1", float, 1.5, "switching gain k1 (Table 1)", lo=0.0, tunable=True),
    Param("k2", float, 0.1, "super-twisting integral gain k2 (Table 1); also scales the adaptive laws",
          lo=0.0, tunable=True),
    Param("b_A", float, 0.05, "adaptation rate of K_A_hat (the paper asks 0 < b_A < 1; > 0 needed "
          "for V of eq. 5.1)", lo=0.0, lo_open=True, tunable=True),
    Param("b_B", float, 0.05, "adaptation rate of K_B_hat (0 < b_B < 1 in the paper)",
          lo=0.0, lo_open=True, tunable=True),
    Param("eps", float, 1e-9, "s_hat = s / max(|s|, eps) (errata 7)", lo=0.0, lo_open=True),
    Param("projection", bool, True,
          "project K_A_hat, K_B_hat onto a box around the nominal values after each update "
          "(errata 8; keeps K_B_hat invertible)"),
    Param("projection_width", float, 0.5,
          "box half-width, relative: |K_hat_ij - K_ij| <= width * max_j |K_ij| (row scale). "
          "Below 1 the box keeps det(K_B_hat) > 0", lo=0.0, hi=1.0, lo_open=True, hi_open=True),
    Param("freeze_on_saturation", bool, True, "no adaptation step while a torque saturates (errata 8)"),
    Param("boundary_layer", bool, False, "s_hat = s / max(|s|, boundary_width) instead of eps"),
    Param("boundary_width", float, 0.01, "boundary-layer width phi", "same as s", lo=0.0, lo_open=True),
)

SUPER_TWISTING = (
    Param("mu", float, 0.5, "exponent of |s|^mu (Table 1)", lo=0.0, hi=1.0, lo_open=True, hi_open=True,
          tunable=True),
)

FRACTIONAL = (
    Param("lambda1", float, 0.1, "weight of D^alpha e in s = e + lambda1 D^alpha e (Table 1)",
          lo=0.0, lo_open=True, tunable=True),
    Param("alpha", float, 0.81, "order of the Caputo derivative (Table 1)", lo=0.0, hi=1.0,
          lo_open=True, hi_open=True, tunable=True),
    Param("fractional_method", str, "gl-soe", "implementation of D^alpha (controller.fractional): 'gl-soe' "
          "full-memory GL with its history as a sum of exponentials (O(1) a step, within ~1e-6 of 'gl-full'), "
          "'gl-full' the O(k) reference, 'gl-short' the last fractional_memory s only (biased once the start "
          "leaves the window), 'oustaloup' a band-limited filter",
          choices=("gl-soe", "gl-full", "gl-short", "oustaloup")),
    Param("fractional_window", int, 64, "exact local window n0 of 'gl-soe'", "samples", lo=8, hi=4096),
    Param("fractional_horizon", int, 100_000_000, "history over which 'gl-soe''s exponential fit of the GL "
          "weights is checked (1e8 samples: 11.6 days at 100 Hz); older samples get weights of the "
          "short-memory kind", "samples", lo=6400, hi=10**12),
    Param("fractional_memory", float, 10.0, "memory length of 'gl-short'", "s", lo=0.0, lo_open=True),
    Param("oustaloup_low", float, 1e-3, "lower edge of the Oustaloup band", "rad/s", lo=0.0, lo_open=True),
    Param("oustaloup_high", float, 1e2, "upper edge of the Oustaloup band (below pi/dt)", "rad/s",
          lo=0.0, lo_open=True),
    Param("oustaloup_order", int, 5, "Oustaloup order N (2N+1 first-order sections)", lo=1, hi=50),
)

PI_GAINS = (
    Param("kp_v", float, 5.0, "proportional gain of the v loop", "1/s", lo=0.0, tunable=True),
    Param("ki_v", float, 5.0, "integral gain of the v loop", "1/s^2", lo=0.0, tunable=True),
    Param("kp_w", float, 5.0, "proportional gain of the w loop", "1/s", lo=0.0, tunable=True),
    Param("ki_w", float, 5.0, "integral gain of the w loop", "1/s^2", lo=0.0, tunable=True),
    Param("anti_windup", bool, True, "stop integrating while a torque saturates"),
)


def _check_plant(values: dict[str, Any]) -> None:
    K_A, K_B = plant_matrices(values["m"], values["J_z"], values["I_w"], values["r"], values["L"],
                              values["c_r"], values["c_w"])
    scale = max(abs(K_B[i][j]) for i in range(2) for j in range(2))
    if not math.isfinite(det(K_B)) or abs(det(K_B)) <= 1e-12 * scale * scale:
        raise SettingsError("L", values["L"], f"nominal K_B {K_B} is singular")


def _check_band(values: dict[str, Any]) -> None:
    if values["oustaloup_low"] >= values["oustaloup_high"]:
        raise SettingsError("oustaloup_low", values["oustaloup_low"],
                            f"must be below oustaloup_high = {values['oustaloup_high']}")


def _check_soe_horizon(values: dict[str, Any]) -> None:
    if values["fractional_horizon"] < 100 * values["fractional_window"]:
        raise SettingsError("fractional_horizon", values["fractional_horizon"],
                            f"must be at least 100 x fractional_window = {100 * values['fractional_window']}")


FO_STA_AC = Schema("fo-sta-ac", PLANT + OUTER + ADAPTIVE + SUPER_TWISTING + FRACTIONAL,
                   (_check_plant, _check_band, _check_soe_horizon))
STA_AC = Schema("sta-ac", PLANT + OUTER + ADAPTIVE + SUPER_TWISTING, (_check_plant,))
SMC_AC = Schema("smc-ac", PLANT + OUTER + ADAPTIVE, (_check_plant,))
PI = Schema("pi", PLANT + OUTER + PI_GAINS, (_check_plant,))

class LazyRegistry(dict):
    """A dict of the built-in entries that, on its first miss (a lookup, ``in`` or an
    iteration for an error message), calls ``on_miss`` once to add installed plugins: the
    entry-point scan costs ~40 ms, too much for every process start."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.on_miss: Callable[[], None] | None = None

    def _load(self) -> bool:
        load, self.on_miss = self.on_miss, None
        if load is None:
            return False
        load()
        return True

    def __missing__(self, key: Any) -> Any:
        if self._load() and dict.__contains__(self, key):
            return dict.__getitem__(self, key)
        raise KeyError(key)

    def __contains__(self, key: object) -> bool:
        return dict.__contains__(self, key) or (self._load() and dict.__contains__(self, key))

    def __iter__(self):
        self._load()
        return dict.__iter__(self)


SCHEMAS: LazyRegistry = LazyRegistry({s.name: s for s in (FO_STA_AC, STA_AC, SMC_AC, PI)})
check_plant = _check_plant  # for a plugin controller's schema: the nominal K_B must be invertible


def describe(controller: str) -> list[dict[str, Any]]:
    """The settings table of one controller (for generated docs)."""
    try:
        return SCHEMAS[controller].describe()
    except KeyError:
        raise SettingsError("controller", controller, f"unknown controller; known: {', '.join(SCHEMAS)}") from None
