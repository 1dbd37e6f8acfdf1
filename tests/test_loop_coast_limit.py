"""The coasting limit: the share of flow it cuts, the look-ahead it reads the band over, and in the client."""

from __future__ import annotations

import numpy as np
import pytest

from emulator.coast_limit import CoastLimit

TS = 900.0
U_MIN = np.array([20.0, 0.0, 0.05])
"""[T_supply, flow of zone 0, flow of zone 1]: zone 1's valve never shuts fully."""


def _band(now: float, later: float, *, after_steps: int, rows: int = 33) -> np.ndarray:
    """A lower bound (rows, 2) of ``now`` degC that rises to ``later`` after ``after_steps`` steps, both zones."""
    lower = np.full((rows, 2), now)
    lower[after_steps:] = later
    return lower


@pytest.mark.parametrize(("y", "expected_flows", "cut"), [
    ((21.0, 21.2), (0.4, 0.3), (False, False)),  # at or below need (lower 21 + margin 0.2): unchanged
    ((21.7, 21.45), (0.2, 0.2375), (True, True)),  # 0.5 K and 0.25 K above: half and a quarter of the range cut
    ((22.5, 23.0), (0.0, 0.05), (True, True)),  # 1 K above or more: shut, to each valve's own minimum
], ids=["below", "partly", "shut"])
def test_the_flow_above_the_need_is_cut_in_proportion(y, expected_flows, cut) -> None:
    limit = CoastLimit(lookahead_h=2.0, gain_per_k=1.0, margin_k=0.2)
    u = np.array([55.0, 0.4, 0.3])
    limited, which = limit.apply(u, np.array(y), _band(21.0, 21.0, after_steps=0), u_min=U_MIN, ts=TS)
    np.testing.assert_allclose(limited, [55.0, *expected_flows])  # the supply temperature is the policy's
    assert which.tolist() == list(cut)


def test_a_band_rising_within_the_look_ahead_holds_the_heat_and_one_beyond_it_does_not() -> None:
    limit = CoastLimit(lookahead_h=2.0, gain_per_k=2.0)  # 8 steps of 15 min
    u, y = np.array([60.0, 0.4, 0.4]), np.array([20.0, 20.0])
    # the band rises from 17 to 21 degC after 8 steps (inside the look-ahead) or 9 (outside)
    inside, cut_inside = limit.apply(u, y, _band(17.0, 21.0, after_steps=8), u_min=U_MIN, ts=TS)
    outside, cut_outside = limit.apply(u, y, _band(17.0, 21.0, after_steps=9), u_min=U_MIN, ts=TS)
    np.testing.assert_allclose(inside, u)
    assert not cut_inside.any()
    np.testing.assert_allclose(outside, [60.0, 0.0, 0.05])  # 3 K above the set-back's need: shut
    assert cut_outside.all()
    assert limit.lookahead_steps(TS) == 8 and limit.lookahead_steps(3600.0) == 2 and limit.lookahead_steps(1e5) == 1
    assert CoastLimit(lookahead_h=0.65).lookahead_steps(TS) == 3  # 2.6 steps, rounded
    assert CoastLimit.effective_steps(np.array([5.4, 5.6, 0.2, 2.5, 3.5])).tolist() == [5, 6, 1, 2, 4]


def test_a_look_ahead_past_the_rows_reads_the_last_row() -> None:
    limit = CoastLimit(lookahead_h=100.0)
    limited, _ = limit.apply(np.array([60.0, 0.4, 0.4]), np.array([20.5, 20.5]), _band(17.0, 21.0, after_steps=32),
                             u_min=U_MIN, ts=TS)
    np.testing.assert_allclose(limited, [60.0, 0.4, 0.4])  # row 32, the band's rise, is inside


def test_flows_already_at_their_minimum_are_not_counted_as_cut() -> None:
    limited, which = CoastLimit(lookahead_h=1.0).apply(np.array([40.0, 0.0, 0.05]), np.array([25.0, 25.0]),
                                                        _band(21.0, 21.0, after_steps=0), u_min=U_MIN, ts=TS)
    np.testing.assert_allclose(limited, [40.0, 0.0, 0.05])
    assert not which.any()


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"lookahead_h": 0.0}, r"CoastLimit.lookahead_h must be a finite number > 0, got 0.0"),
    ({"lookahead_h": float("inf")}, r"CoastLimit.lookahead_h must be a finite number > 0, got inf"),
    ({"lookahead_h": 2.0, "gain_per_k": -1.0}, r"CoastLimit.gain_per_k must be a finite number > 0, got -1.0"),
    ({"lookahead_h": 2.0, "margin_k": float("nan")}, r"CoastLimit.margin_k must be a finite number >= 0, got nan"),
    ({"lookahead_h": 2.0, "adapt_h_per_k": -0.5}, r"CoastLimit.adapt_h_per_k must be a finite number >= 0, got -0.5"),
], ids=["zero-look-ahead", "infinite-look-ahead", "negative-gain", "nan-margin", "negative-adapt"])
def test_bad_settings_are_refused(kwargs, message) -> None:
    with pytest.raises(ValueError, match=message):
        CoastLimit(**kwargs)


def test_shapes_that_are_not_the_hydronic_layout_are_refused() -> None:
    with pytest.raises(ValueError, match=r"expects u_now and u_min \(3,\) = \[T_supply, one flow per zone\] and "
                                         r"lower \(>= 2, 2\); got u_now \(2,\), u_min \(3,\), lower \(33, 2\)"):
        CoastLimit(lookahead_h=1.0).apply(np.array([40.0, 0.1]), np.array([21.0, 21.0]),
                                          _band(21.0, 21.0, after_steps=0), u_min=U_MIN, ts=TS)


def test_the_bound_now_is_not_part_of_the_look_ahead() -> None:
    """Row 0 is the bound now; the need is that of the steps the control acts towards, rows 1 .. L."""
    lower = _band(21.0, 17.0, after_steps=1)  # occupied now, set-back from the next step on
    limited, which = CoastLimit(lookahead_h=2.0).apply(np.array([60.0, 0.4, 0.4]), np.array([20.0, 20.0]), lower,
                                                        u_min=U_MIN, ts=TS)
    np.testing.assert_allclose(limited, [60.0, 0.0, 0.05])  # 3 K above the set-back's 17 degC
    assert which.all()


def test_a_flow_answered_below_the_minimum_is_not_raised() -> None:
    limited, which = CoastLimit(lookahead_h=1.0).apply(np.array([40.0, 0.2, 0.01]), np.array([25.0, 25.0]),
                                                        _band(21.0, 21.0, after_steps=0), u_min=U_MIN, ts=TS)
    np.testing.assert_allclose(limited, [40.0, 0.0, 0.01])  # zone 1's 0.01 stays below its 0.05 minimum
    assert which.tolist() == [True, False]


def test_each_zone_reads_its_own_look_ahead() -> None:
    limit = CoastLimit(lookahead_h=2.0, gain_per_k=2.0)
    lower = _band(17.0, 21.0, after_steps=6)
    limited, which = limit.apply(np.array([60.0, 0.4, 0.4]), np.array([20.0, 20.0]), lower, u_min=U_MIN, ts=TS,
                                 lookahead=np.array([6.0, 5.4]))  # zone 1's 5.4 rounds to 5 steps: rise unseen
    np.testing.assert_allclose(limited, [60.0, 0.4, 0.05])
    assert which.tolist() == [False, True]


def test_the_look_ahead_grows_for_a_zone_too_cold_at_its_band_rise_and_shrinks_for_one_too_warm() -> None:
    limit = CoastLimit(lookahead_h=2.0, margin_k=0.2, adapt_h_per_k=2.0)
    before, now = np.array([17.0, 17.0, 21.0]), np.array([21.0, 21.0, 21.0])
    y = np.array([20.7, 21.45, 19.0])  # 0.5 K below 21.2, 0.25 K above it; zone 2's band did not rise
    new = limit.adapt(np.array([8.0, 8.0, 8.0]), y, now, before, ts=TS, max_steps=32)
    np.testing.assert_allclose(new, [8.0 + 2.0 * 4 * 0.5, 8.0 - 2.0 * 4 * 0.25, 8.0])  # 4 steps per hour
    np.testing.assert_allclose(limit.adapt(np.array([30.0, 2.0, 8.0]), np.array([18.0, 25.0, 19.0]), now, before,
                                           ts=TS, max_steps=32), [32.0, 1.0, 8.0])  # within 1 .. max_steps
    fixed = CoastLimit(lookahead_h=2.0, margin_k=0.2)
    np.testing.assert_allclose(fixed.adapt(np.array([8.0, 8.0, 8.0]), y, now, before, ts=TS, max_steps=32), 8.0)


@pytest.mark.parametrize(("call", "message"), [
    (lambda c: c.apply(np.array([40.0, 0.1, 0.1]), np.array([np.nan, 21.0]), _band(21.0, 21.0, after_steps=0),
                       u_min=U_MIN, ts=TS), r"CoastLimit: y must be finite degC, got \[nan, 21.0\]"),
    (lambda c: c.apply(np.array([40.0, 0.1, 0.1]), np.array([21.0, 21.0]), _band(21.0, 21.0, after_steps=0),
                       u_min=U_MIN[:2], ts=TS), r"got u_now \(3,\), u_min \(2,\), lower \(33, 2\)"),
    (lambda c: c.apply(np.array([40.0, 0.1, 0.1]), np.array([21.0, 21.0]), _band(21.0, 21.0, after_steps=0),
                       u_min=U_MIN, ts=0.0), r"CoastLimit: the step ts must be a finite number > 0 s, got 0.0"),
    (lambda c: c.apply(np.array([40.0, 0.1, 0.1]), np.array([21.0, 21.0]), _band(21.0, 21.0, after_steps=0),
                       u_min=U_MIN, ts=TS, lookahead=np.array([4.0])),
     r"CoastLimit: lookahead must be \(2,\) finite steps >= 0, one per zone; got \[4.0\] of shape \(1,\)"),
    (lambda c: c.apply(np.array([40.0, 0.1, 0.1]), np.array([21.0, 21.0]), _band(21.0, 21.0, after_steps=0),
                       u_min=U_MIN, ts=TS, lookahead=np.array([4.0, np.nan])), r"got \[4.0, nan\] of shape \(2,\)"),
    (lambda c: c.adapt(np.array([4.0, 4.0]), np.array([21.0]), np.array([21.0, 21.0]), np.array([17.0, 17.0]),
                       ts=TS, max_steps=32), r"lookahead must be \(1,\) finite steps"),
    (lambda c: c.adapt(np.array([4.0, 4.0]), np.array([21.0, 21.0]), np.array([21.0]), np.array([17.0, 17.0]),
                       ts=TS, max_steps=32), r"expects y, lower_now and lower_before of one value per zone \(2,\); "
                                             r"got \(2,\), \(1,\), \(2,\)"),
    (lambda c: c.adapt(np.array([4.0, 4.0]), np.array([21.0, 21.0]), np.array([21.0, 21.0]),
                       np.array([17.0, 17.0]), ts=TS, max_steps=0), r"expects max_steps >= 1, got 0"),
    (lambda c: c.adapt(np.array([4.0, 4.0]), np.array([21.0, 21.0]), np.array([21.0, np.inf]),
                       np.array([17.0, 17.0]), ts=TS, max_steps=32), r"CoastLimit: lower_now must be finite degC"),
    (lambda c: c.apply(np.array([40.0, 0.1, 0.1]), np.array(21.0), _band(21.0, 21.0, after_steps=0), u_min=U_MIN,
                       ts=TS), r"CoastLimit: y must be one temperature per zone, \(nz,\) degC; got shape \(\)"),
    (lambda c: c.adapt(np.array([4.0, 4.0]), np.full((1, 2), 21.0), np.array([21.0, 21.0]), np.array([17.0, 17.0]),
                       ts=TS, max_steps=32), r"y must be one temperature per zone, \(nz,\) degC; got shape \(1, 2\)"),
], ids=["nan-y", "u-min-shape", "zero-step", "look-ahead-shape", "nan-look-ahead", "adapt-y-shape",
        "adapt-bound-shape", "no-steps", "infinite-bound", "scalar-y",
        "adapt-2d-y"])
def test_bad_measurements_and_shapes_are_named(call, message) -> None:
    with pytest.raises(ValueError, match=message):
        call(CoastLimit(lookahead_h=1.0))
