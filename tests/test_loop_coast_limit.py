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
], ids=["zero-look-ahead", "infinite-look-ahead", "negative-gain", "nan-margin"])
def test_bad_settings_are_refused(kwargs, message) -> None:
    with pytest.raises(ValueError, match=message):
        CoastLimit(**kwargs)


def test_shapes_that_are_not_the_hydronic_layout_are_refused() -> None:
    with pytest.raises(ValueError, match=r"expects u_now \(3,\) = \[T_supply, one flow per zone\] and lower "
                                         r"\(>= 2, 2\); got u_now \(2,\), lower \(33, 2\)"):
        CoastLimit(lookahead_h=1.0).apply(np.array([40.0, 0.1]), np.array([21.0, 21.0]),
                                          _band(21.0, 21.0, after_steps=0), u_min=U_MIN, ts=TS)
