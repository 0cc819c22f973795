"""Settings: declared once, validated, errors name the setting and the value; live tuning."""
from __future__ import annotations

import math

import pytest

from controller import SCHEMAS, SettingsError, describe, make_controller, make_trajectory
from controller.model import plant_matrices

CIRCLE = make_trajectory("circle", {})


@pytest.mark.parametrize("name,settings,key", [
    ("fo-sta-ac", {"alpha": 1.0}, "alpha"),
    ("fo-sta-ac", {"alpha": 0.0}, "alpha"),
    ("fo-sta-ac", {"alpha": -0.5}, "alpha"),
    ("fo-sta-ac", {"k1": -1.0}, "k1"),
    ("fo-sta-ac", {"k2": float("nan")}, "k2"),
    ("fo-sta-ac", {"K_v": float("inf")}, "K_v"),
    ("fo-sta-ac", {"lambda1": 0.0}, "lambda1"),
    ("fo-sta-ac", {"mu": 1.5}, "mu"),
    ("fo-sta-ac", {"b_A": 0.0}, "b_A"),
    ("fo-sta-ac", {"kappa": 1.0}, "kappa"),
    ("fo-sta-ac", {"fractional_method": "magic"}, "fractional_method"),
    ("fo-sta-ac", {"oustaloup_order": 2.5}, "oustaloup_order"),
    ("fo-sta-ac", {"oustaloup_low": 10.0, "oustaloup_high": 1.0}, "oustaloup_low"),
    ("fo-sta-ac", {"projection": "yes"}, "projection"),
    ("fo-sta-ac", {"projection_width": 1.0}, "projection_width"),
    ("fo-sta-ac", {"tau_max": 0.0}, "tau_max"),
    ("fo-sta-ac", {"m": -9.0}, "m"),
    ("fo-sta-ac", {"r": True}, "r"),
    ("sta-ac", {"alpha": 0.5}, "alpha"),      # not a setting of the integer-order baseline
    ("smc-ac", {"mu": 0.5}, "mu"),
    ("pi", {"kp_v": -1.0}, "kp_v"),
    ("pi", {"k1": 1.0}, "k1"),
    ("fo-sta-ac", {"name": "pi"}, "name"),
])
def test_bad_settings_name_the_setting(name, settings, key):
    with pytest.raises(SettingsError) as ei:
        make_controller(name, settings, CIRCLE, 0.01)
    err = ei.value
    assert isinstance(err, ValueError)
    assert err.key == key
    assert repr(key) in str(err)
    assert repr(settings.get(key, err.value)) in str(err) or repr(err.value) in str(err)


def test_singular_nominal_K_B_is_refused(monkeypatch):
    import controller.settings as settings_mod
    monkeypatch.setattr(settings_mod, "plant_matrices",
                        lambda *a: (((-1.0, 0.0), (0.0, -1.0)), ((1.0, 1.0), (1.0, 1.0))))
    with pytest.raises(SettingsError) as ei:
        make_controller("fo-sta-ac", {}, CIRCLE, 0.01)
    assert ei.value.key == "L" and "singular" in str(ei.value)


def test_oustaloup_band_above_nyquist_is_refused_with_its_name():
    with pytest.raises(SettingsError) as ei:
        make_controller("fo-sta-ac", {"fractional_method": "oustaloup", "oustaloup_high": 100.0}, CIRCLE, 0.05)
    assert ei.value.key == "oustaloup_high"  # pi / 0.05 = 62.8 rad/s


def test_unknown_controller_and_bad_dt():
    with pytest.raises(SettingsError) as ei:
        make_controller("lqr", {}, CIRCLE, 0.01)
    assert ei.value.key == "controller"
    for dt in (0.0, -0.01, float("nan")):
        with pytest.raises(SettingsError) as ei:
            make_controller("pi", {}, CIRCLE, dt)
        assert ei.value.key == "dt"


def test_defaults_are_the_papers_and_the_notes():
    s = SCHEMAS["fo-sta-ac"].parse({})
    assert (s.alpha, s.mu, s.lambda1, s.k1, s.k2) == (0.81, 0.5, 0.1, 1.5, 0.1)  # Table 1
    assert (s.r, s.L, s.m, s.J_z, s.I_w, s.a0) == (0.095, 0.330, 9.0, 0.35, 0.001, 0.10)  # Table 2
    assert (s.c_r, s.c_w, s.tau_max, s.K_v, s.K_w, s.b_A, s.b_B, s.eps, s.model_scale) == \
        (1.0, 0.1, 5.0, 5.0, 5.0, 0.05, 0.05, 1e-9, 0.8)
    assert (s.k_x, s.k_y) == (1.0, 1.0)
    c = make_controller("fo-sta-ac", {}, CIRCLE, 0.01)
    KA, KB = plant_matrices(9.0, 0.35, 0.001, 0.095, 0.33, 1.0, 0.1)
    st = c.state()
    assert st["KB_hat_00"] == pytest.approx(0.8 * KB[0][0])
    assert st["KA_hat_11"] == pytest.approx(0.8 * KA[1][1])
    # K_B by hand: m_eff = 9 + 2e-3/0.095^2, 1/(r m_eff)
    assert KB[0][0] == pytest.approx(1 / (0.095 * (9 + 0.002 / 0.095**2)))
    assert KB[1][1] == pytest.approx(0.165 / (0.095 * (0.35 + 0.002 * 0.165**2 / 0.095**2)))
    assert KA[0][0] < 0 and KA[1][1] < 0  # errata 1


def test_describe_lists_every_setting_once_with_type_default_range_description():
    for name, schema in SCHEMAS.items():
        rows = describe(name)
        names = [r["name"] for r in rows]
        assert len(names) == len(set(names)) == len(schema.params)
        for r in rows:
            assert set(r) >= {"name", "type", "default", "range", "description"}
            assert r["description"]
    alpha = next(r for r in describe("fo-sta-ac") if r["name"] == "alpha")
    assert alpha["range"] == "(0, 1)" and alpha["default"] == 0.81 and alpha["tunable"]


def test_toml_like_table_is_accepted():
    c = make_controller("fo-sta-ac", {"name": "fo-sta-ac", "k1": 2, "projection": False,
                                      "fractional_method": "oustaloup"}, CIRCLE, 0.01)
    assert c.get_param("k1") == 2.0 and isinstance(c.settings.k1, float)


def test_live_tuning():
    c = make_controller("fo-sta-ac", {}, CIRCLE, 0.01)
    assert set(c.tunable) >= {"k1", "k2", "lambda1", "alpha", "mu", "K_v", "K_w", "k_x", "k_y"}
    c.set_param("k1", 2.5)
    assert c.get_param("k1") == 2.5
    with pytest.raises(SettingsError) as ei:
        c.set_param("k1", -1.0)
    assert ei.value.key == "k1"
    assert c.get_param("k1") == 2.5  # unchanged by the refused value
    with pytest.raises(SettingsError) as ei:
        c.set_param("alpha", 1.2)
    assert ei.value.key == "alpha"
    with pytest.raises(SettingsError) as ei:
        c.set_param("m", 10.0)  # a plant value is not live-tunable
    assert ei.value.key == "m"
    with pytest.raises(SettingsError):
        c.get_param("nope")
    c.set_param("alpha", 0.5)
    assert c._frac.alpha == 0.5  # the operator was rebuilt
    p = make_controller("pi", {}, CIRCLE, 0.01)
    assert set(p.tunable) >= {"kp_v", "ki_v", "kp_w", "ki_w"}
    assert math.isfinite(p.get_param("anti_windup"))


def test_attribute_reads_are_the_values_and_do_not_hide_the_mapping():
    from controller.settings import Param, Schema

    sch = Schema("t", (Param("k1", float, 1.5, "gain"), Param("keys", float, 2.0, "a name the class has")))
    s = sch.parse({})
    assert s.k1 == 1.5 and "k1" in vars(s)  # a plain attribute: no __getattr__ call per read
    assert callable(s.keys) and s["keys"] == 2.0  # Mapping's method stays the method
    t = s.replace(k1=3.0)
    assert t.k1 == 3.0 and s.k1 == 1.5
    with pytest.raises(AttributeError):
        s.k1 = 2.0
    with pytest.raises(AttributeError):
        s.nope
