"""Real-time step lateness (hil/pacing.py): exact percentiles and missed deadlines."""
import numpy as np

from hil.pacing import Lateness


def test_lateness_is_the_send_time_against_the_slot_with_exact_percentiles():
    rng = np.random.default_rng(7)
    slot = 0.001
    late = rng.exponential(0.0002, 5000)
    late[[10, 20, 30]] = [0.001, 0.0015, 0.004]  # three steps a whole slot late or more
    lat = Lateness(wall0=100.0, slot_s=slot)
    for k, x in enumerate(late):
        lat.mark(k, 100.0 + k * slot + x)
    s = lat.summary()
    got = np.array([s["lateness_p50_s"], s["lateness_p99_s"], s["lateness_p999_s"], s["lateness_max_s"]])
    want = np.array([*np.percentile(late, [50, 99, 99.9]), late.max()])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)  # only the subtraction's rounding
    assert s["missed_deadlines"] == int(np.sum(late >= slot)) >= 3
    assert s["lateness_steps"] == 5000 and s["deadline_slot_s"] == slot


def test_no_steps_no_figures():
    assert Lateness(0.0, 0.01).summary() == {"lateness_steps": 0, "missed_deadlines": 0}
