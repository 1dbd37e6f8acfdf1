"""OnnxPolicy on its own: loading checks, and the hard guarantees of predict over random inputs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service.errors import InvalidInput, ModelLoadError
from service.model_contract import INPUT_TENSORS
from service.policy import FALLBACKS, OnnxPolicy, float32_inside, probe_inputs
from service.schemas import FALLBACK_NAMES
from tests.fixtures.onnx_models import affine_law, write_policy_onnx

CASES = [(6, 7, 3, 32, 32), (1, 1, 1, 1, 1), (4, 3, 5, 8, 16)]
IDS = ["6zones", "minimal", "P8-N16"]


@pytest.fixture(scope="module", params=CASES, ids=IDS)
def policy(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> OnnxPolicy:
    ny, nu, nd, p, n = request.param
    path = write_policy_onnx(tmp_path_factory.mktemp("p") / "policy.onnx", ny=ny, nu=nu, nd=nd, past_window=p,
                             horizon=n, gain=10.0, input_min=[-1.0] * nu, input_max=[2.0] * nu,
                             kind="nan_if_negative_past")
    return OnnxPolicy.load(path)


def _inputs(policy: OnnxPolicy, rng: np.random.Generator, batch: int) -> dict[str, np.ndarray]:
    shapes = policy.shapes
    a = rng.uniform(-2.0, 3.0, (batch, *shapes["input_lower"]))
    b = rng.uniform(-2.0, 3.0, (batch, *shapes["input_lower"]))
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    hi = np.maximum(hi, -1.0)
    lo = np.minimum(lo, 2.0)  # every interval meets the physical limits [-1, 2]
    with_past = bool(rng.integers(2))  # the past inputs and disturbances sent, or left to their defaults
    return {
        "past_outputs": rng.normal(15.0, 10.0, (batch, *shapes["past_outputs"])),  # some rows negative: NaN
        "past_inputs": rng.uniform(-1.0, 2.0, (batch, *shapes["past_inputs"])) if with_past else None,
        "past_disturbances": rng.normal(0.0, 5.0, (batch, *shapes["past_disturbances"])) if with_past else None,
        "output_lower": np.full((batch, *shapes["output_lower"]), 20.0),
        "output_upper": np.full((batch, *shapes["output_upper"]), 23.0),
        "input_lower": lo,
        "input_upper": hi,
        "disturbance_forecast": rng.normal(0.0, 5.0, (batch, *shapes["disturbance_forecast"])),
    }


@settings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**31 - 1), batch=st.integers(1, 9))
def test_controls_are_finite_inside_the_bounds_and_the_limits(policy: OnnxPolicy, seed: int, batch: int) -> None:
    inputs = _inputs(policy, np.random.default_rng(seed), batch)
    out = policy.predict(inputs)
    lower = np.maximum(inputs["input_lower"], -1.0).astype(np.float32)
    upper = np.minimum(inputs["input_upper"], 2.0).astype(np.float32)
    assert out.controls.shape == (batch, policy.horizon, policy.nu) and out.controls.dtype == np.float32
    assert np.isfinite(out.controls).all()
    assert np.all(out.controls >= lower) and np.all(out.controls <= upper)
    poisoned = (inputs["past_outputs"] < 0).any(axis=(1, 2))
    assert out.fallback.tolist() == poisoned.tolist()
    np.testing.assert_allclose(out.controls[poisoned], ((lower + upper) / 2)[poisoned], atol=1e-6)
    assert np.all(out.clipped[poisoned] == 0) and np.all(out.clipped <= policy.horizon * policy.nu)


def test_fallback_table_matches_the_schema() -> None:
    assert tuple(FALLBACKS) == FALLBACK_NAMES == ("midpoint", "lower", "upper")
    lower, upper = np.array([[0.0, 1.0]]), np.array([[2.0, 5.0]])
    assert [FALLBACKS[name](lower, upper).tolist() for name in FALLBACK_NAMES] == [[[1.0, 3.0]], [[0.0, 1.0]],
                                                                                   [[2.0, 5.0]]]


def test_unknown_fallback_lists_the_choices(tmp_path: Path) -> None:
    path = write_policy_onnx(tmp_path / "p.onnx", ny=1, nu=1, nd=1)
    with pytest.raises(ValueError, match=r"fallback must be one of \['midpoint', 'lower', 'upper'\], got 'zero'"):
        OnnxPolicy.load(path, fallback="zero")


def test_load_reads_identity_and_metadata(tmp_path: Path) -> None:
    import hashlib

    path = write_policy_onnx(tmp_path / "house.onnx", ny=2, nu=3, nd=1, input_min=[20, 0, 0], input_max=[70, 1, 1],
                             past_input_default=[45.0, 0.25, 0.5], model_version="2026-12-13")
    policy = OnnxPolicy.load(path)
    assert (policy.name, policy.version, policy.sha256) == ("house", "2026-12-13",
                                                          hashlib.sha256(path.read_bytes()).hexdigest())
    assert policy.info.input_min == [20.0, 0.0, 0.0] and policy.info.input_names == ["input_0", "input_1", "input_2"]
    assert policy.info.past_input_default == [45.0, 0.25, 0.5]
    probe = probe_inputs(policy)
    assert {k: v.shape for k, v in probe.items()} == {
        "past_outputs": (1, 32, 2), "past_inputs": (1, 32, 3), "past_disturbances": (1, 32, 1),
        "output_lower": (1, 32, 2), "output_upper": (1, 32, 2),
        "input_lower": (1, 32, 3), "input_upper": (1, 32, 3), "disturbance_forecast": (1, 32, 1),
        "previous_controls": (1, 32, 3)}
    np.testing.assert_array_equal(probe["past_inputs"][0], np.tile([45.0, 0.25, 0.5], (32, 1)))
    assert not probe["past_disturbances"].any()
    assert np.isnan(probe["previous_controls"]).all()  # none: the probe is a cold start
    assert policy.cold_start_passes == policy.info.cold_start_passes == 1


def test_load_of_a_missing_file_names_it(tmp_path: Path) -> None:
    with pytest.raises(ModelLoadError, match=r"model 'gone': cannot read .*gone.onnx: No such file"):
        OnnxPolicy.load(tmp_path / "gone.onnx")


def test_a_model_with_infinite_input_limits_is_refused_naming_the_input(tmp_path: Path) -> None:
    # the limits fill left-out input bounds: an infinite one would refuse every request that leaves them out
    path = tmp_path / "p.onnx"
    write_policy_onnx(path, ny=2, nu=3, nd=1, past_window=4, horizon=3)
    model = onnx.load(str(path))
    limits = next(p for p in model.metadata_props if p.key == "input_max")
    limits.value = json.dumps([80.0, float("inf"), 0.1])  # what a writer that skips encode_metadata could store
    onnx.save(model, str(path))
    with pytest.raises(ModelLoadError, match=r"input limits for 'input_1' must be finite numbers with "
                                             r"min <= max, got 0.0, inf"):
        OnnxPolicy.load(path)


def test_non_finite_input_names_the_batch_row_and_cell(tmp_path: Path) -> None:
    policy = OnnxPolicy.load(write_policy_onnx(tmp_path / "p.onnx", ny=2, nu=1, nd=1))
    inputs = {name: np.zeros((3, *policy.shapes[name]), dtype=np.float32) for name in INPUT_TENSORS}
    inputs["input_upper"] += 1.0
    inputs["disturbance_forecast"][2, 4, 0] = np.nan
    with pytest.raises(InvalidInput, match=r"^row 2: disturbance_forecast\[4\]\[0\]: expected a finite number, "
                                           r"got nan$"):
        policy.predict(inputs, row_prefix=lambda row: f"row {row}: ")


@pytest.mark.parametrize(("lower", "upper"), [(0.2000000049, 0.5999999951), (0.1999999951, 0.6000000049),
                                              (-60.00000001, 80.00000001), (0.25, 0.75)],
                         ids=["inexact-inside", "inexact-outside", "negative", "exact"])
def test_float32_inside_gives_the_closest_float32_bounds_inside(lower: float, upper: float) -> None:
    lo, hi = float32_inside(np.array([lower]), np.array([upper]))
    assert lo.dtype == hi.dtype == np.float32
    assert lower <= float(lo[0]) and float(np.nextafter(lo[0], np.float32(-np.inf))) < lower  # the smallest above
    assert float(hi[0]) <= upper and float(np.nextafter(hi[0], np.float32(np.inf))) > upper  # the largest below


def test_float32_inside_of_a_band_narrower_than_float32_is_the_nearest_float32() -> None:
    lo, hi = float32_inside(np.array([0.2000000049]), np.array([0.2000000050]))
    assert lo[0] == hi[0] == np.float32(0.2000000049)


def test_float32_inside_passes_what_is_refused_later_through() -> None:
    lo, hi = float32_inside(np.array([1e39, 0.5, np.nan]), np.array([2e39, 0.4, 1.0]))
    assert np.isinf(lo[0]) and np.isinf(hi[0])  # beyond float32: inf, refused as not finite
    assert lo[1] > hi[1]  # lower > upper stays so, refused with both values
    assert np.isnan(lo[2]) and hi[2] == np.float32(1.0)


def test_answers_stay_inside_bounds_float32_cannot_hold(tmp_path: Path) -> None:
    path = write_policy_onnx(tmp_path / "p.onnx", ny=1, nu=2, nd=1, past_window=2, horizon=3, kind="affine",
                             gain=50.0, input_min=[0.0, 0.0], input_max=[1.0, 1.0])
    policy = OnnxPolicy.load(path)
    rng = np.random.default_rng(0)
    lower = np.full((4, 3, 2), 0.2000000049)  # float32: 0.2 is below it, 0.6 above the upper bound
    upper = np.full((4, 3, 2), 0.5999999951)
    out = policy.predict({"past_outputs": rng.uniform(-50, 50, (4, 2, 1)), "output_lower": np.zeros((4, 3, 1)),
                          "output_upper": np.ones((4, 3, 1)), "input_lower": lower, "input_upper": upper,
                          "disturbance_forecast": rng.uniform(-50, 50, (4, 3, 1))})
    controls = out.controls.astype(np.float64)
    assert out.clipped.sum() > 0  # the network's answers reach both bounds
    assert np.all(controls >= lower) and np.all(controls <= upper)


def test_left_out_past_inputs_and_disturbances_get_the_documented_defaults(tmp_path: Path) -> None:
    """past_inputs: the metadata's past_input_default on every row; past_disturbances: each request's forecast row 0
    on every row. The affine law reads both (mean over time @ Kp, @ Gp), so the answer shows what reached it."""
    path = write_policy_onnx(tmp_path / "p.onnx", ny=2, nu=2, nd=2, past_window=5, horizon=4, gain=0.05, seed=3,
                             input_min=[0.0, 0.0], input_max=[10.0, 10.0], past_input_default=[7.5, 2.5])
    policy = OnnxPolicy.load(path)
    rng = np.random.default_rng(1)
    given = {"past_outputs": rng.normal(21.0, 1.0, (3, 5, 2)), "output_lower": np.full((3, 4, 2), 20.0),
             "output_upper": np.full((3, 4, 2), 23.0), "disturbance_forecast": rng.normal(0.0, 5.0, (3, 4, 2))}
    out = policy.predict({**given, "past_inputs": None, "past_disturbances": None})
    filled = {**given, "input_lower": np.zeros((3, 4, 2)), "input_upper": np.full((3, 4, 2), 10.0),
              "past_inputs": np.tile([7.5, 2.5], (3, 5, 1)),
              "past_disturbances": np.repeat(given["disturbance_forecast"][:, :1], 5, axis=1)}
    expected = affine_law(filled, gain=0.05, seed=3)
    assert out.clipped.sum() == 0 and not out.fallback.any()
    np.testing.assert_allclose(out.controls, expected, rtol=1e-5, atol=1e-4)
    # sent, they are what the graph gets (the answer differs from the defaults' by what the law reads of them)
    sent = {**filled, "past_inputs": rng.uniform(0.0, 10.0, (3, 5, 2)),
            "past_disturbances": rng.normal(0.0, 5.0, (3, 5, 2))}
    answer = policy.predict(sent).controls
    np.testing.assert_allclose(answer, affine_law(sent, gain=0.05, seed=3), rtol=1e-5, atol=1e-4)
    assert np.abs(answer - out.controls).max() > 0.01


def test_a_non_finite_forecast_is_blamed_when_it_fills_the_past_disturbances(tmp_path: Path) -> None:
    policy = OnnxPolicy.load(write_policy_onnx(tmp_path / "p.onnx", ny=1, nu=1, nd=1, past_window=3, horizon=2))
    inputs = {name: np.zeros((1, *policy.shapes[name])) for name in INPUT_TENSORS}
    inputs["input_upper"] += 1.0
    inputs["past_disturbances"] = None
    inputs["disturbance_forecast"][0, 0, 0] = 1e39  # beyond float32, also row 0 of the left-out past
    with pytest.raises(InvalidInput, match=r"^disturbance_forecast\[0\]\[0\]: expected a number within float32's "
                                           r"range \(\|x\| <= 3.4e38\), got 1e\+39$"):
        policy.predict(inputs)


def test_a_model_of_an_older_schema_version_is_refused_at_load_naming_the_key(tmp_path: Path) -> None:
    """A model exported before previous_controls (schema "2", no cold_start_passes): the version is named, with
    expected and actual, not the missing key it implies."""
    path = write_policy_onnx(tmp_path / "old.onnx", ny=2, nu=1, nd=1,
                             metadata_overrides={"dpc_schema_version": "2", "cold_start_passes": None})
    with pytest.raises(ModelLoadError, match=r"^model 'old': metadata 'dpc_schema_version' is '2', expected '3' "
                                             r"\(graph inputs \['past_outputs', 'past_inputs', 'past_disturbances', "
                                             r"'output_lower', 'output_upper', 'input_lower', 'input_upper', "
                                             r"'disturbance_forecast', 'previous_controls'\]\); export the policy "
                                             r"again with this version$"):
        OnnxPolicy.load(path)


@pytest.mark.parametrize(("value", "message"), [
    ("[0.5]", r"metadata 'past_input_default' must be a list of nu=2 entries, got \[0.5\]"),
    ('[0.5, "on"]', r"metadata 'past_input_default' for 'input_1' must be a finite number, got 'on'"),
    ("[0.5, true]", r"metadata 'past_input_default' for 'input_1' must be a finite number, got True"),
    ("[0.5, NaN]", r"metadata 'past_input_default' for 'input_1' must be a finite number, got nan"),
    (None, r"ONNX metadata is missing keys \['past_input_default'\]"),
], ids=["short", "string", "boolean", "nan", "missing"])
def test_a_bad_past_input_default_is_refused_naming_it(tmp_path: Path, value: str | None, message: str) -> None:
    path = write_policy_onnx(tmp_path / "p.onnx", ny=2, nu=2, nd=1, metadata_overrides={"past_input_default": value})
    with pytest.raises(ModelLoadError, match=message):
        OnnxPolicy.load(path)
