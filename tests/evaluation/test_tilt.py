"""benchmarks/tilt.py: the table's normal from the frame's true axes, and the threshold sweep."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from benchmarks.tilt import angle_deg, summary, table_normal, threshold_sweep


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(3, 8), st.integers(0, 2))
def test_the_table_normal_is_the_axis_most_instances_share(seed, upright, tilted):
    # Upright instances share the normal up to the annotation's noise; tilted ones are 5-20
    # degrees off in random directions, and fewer.
    rng = np.random.default_rng(seed)
    n = _unit(rng.normal(size=3))
    side = _unit(np.cross(n, rng.normal(size=3)))
    zs = [_unit(n + np.radians(0.3) * rng.normal(size=3)) for _ in range(upright)]
    for _ in range(min(tilted, upright - 1)):
        a = np.radians(rng.uniform(5, 20))
        zs.append(np.cos(a) * n + np.sin(a) * _unit(np.cross(n, side) * rng.normal() + side * rng.normal()))
    got = table_normal(np.array(zs))
    assert angle_deg(got, n) < 2.0


def test_summary_and_sweep_count_what_they_say():
    rows = [
        {"category": "c", "tilt": 0.0, "z_err": 2.0, "own_err": 12.0, "own_to_table": 11.0},
        {"category": "c", "tilt": 0.5, "z_err": 12.0, "own_err": 6.0, "own_to_table": 6.0},
        {"category": "c", "tilt": 15.0, "z_err": 15.0, "own_err": 4.0, "own_to_table": 17.0},
        {"category": "c", "tilt": 90.0, "z_err": 90.0, "own_err": 80.0, "own_to_table": 10.0},
    ]
    s = summary(rows)
    assert s["n"] == 4 and s["upright"] == 50.0 and s["upright_z10"] == 50.0
    assert s["tilted_z10"] == 0.0 and s["tilted_tilt_median"] == 15.0 and s["tilted_own_err_median"] == 4.0
    assert (s["lying"], s["lying_z10"], s["lying_own_to_table_median"]) == (1, 0, 10.0)
    # A z stood upright is wrong by its tilt, else by stage 2's own error. At 15 degrees the first
    # two are stood upright (0 and 0.5 off), the tilted one keeps its own 4, the lying one is stood
    # upright (90 off): three of four; at 20 the tilted one is stood upright too (15 off).
    assert threshold_sweep(rows) == {0: 50.0, 5: 50.0, 10: 50.0, 15: 75.0, 20: 50.0, 25: 50.0, 30: 50.0,
                                     40: 50.0}
