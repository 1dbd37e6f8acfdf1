"""Export of a trained policy (a :class:`~training.policy.DPCPolicy` or a :class:`~training.ensemble.PolicyEnsemble`)
to ``policy.onnx`` (contract: service/model_contract.py).

The graph takes the contract's tensors by name with a dynamic batch dimension and returns ``controls`` (B, N, nu)
in physical units: the model's observer (:class:`training.observer.StateObserver`: the past window to the state
now, one matrix product per kernel), then the policy on the state, the bounds and the forecast; the
normalisation and the sigmoid scaling are inside it. Inputs and
output are float32 (the contract). Inside, the graph computes in ``float32`` (the default) or in ``float64``.

The float32 graph folds the feature normalisation into the first layer (:class:`_FoldedPolicy`): about 25 nodes
instead of 80, and 45-60 % of the unfolded graph's onnxruntime time in a side-by-side run (the float64 graph takes
about twice the unfolded float32 one). In float32 the GEMMs of onnxruntime and torch sum in different orders, and
the sigmoid scaling multiplies the difference by the input range (60 K of supply temperature); on trained policies
that was 4.6e-5 to 1.1e-4 against the 1e-4 tolerance, in float64 about 1e-5. :func:`export_checked` therefore
writes float32 and falls back to float64 when the float32 graph misses the tolerance. The contract's
``metadata_props`` are written with :func:`service.model_contract.encode_metadata`, which validates them.
:func:`check_parity` compares onnxruntime with the policy itself in torch (unfolded, in the graph's precision) on
random feature sets, so it checks the folding too. An ensemble's members are stacked into one network over a
member axis when they have equal widths and activation (:class:`_StackedEnsemble`), else their graphs are
side by side with their mean.
"""

from __future__ import annotations

import copy
import hashlib
import io
import os
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import torch
from torch import Tensor, nn

from service.model_contract import INPUT_TENSORS, OUTPUT_TENSOR, SCHEMA_VERSION, encode_metadata
from training.data import Dataset
from training.ensemble import PolicyEnsemble, members_of
from training.observer import StateObserver
from training.policy import DPCPolicy, PolicyInputs
from training.refinement import TrajectoryRefinement

__all__ = ["OPSET", "PARITY_TOLERANCE", "PRECISIONS", "REFINED_PARITY_MAX", "REFINED_PARITY_SHARE", "ExportError",
           "ServedLaw", "check_parity", "export_checked", "export_policy", "policy_metadata", "random_contract_inputs"]

OPSET = 17
PARITY_TOLERANCE = 1e-4
"""Largest accepted |onnxruntime - torch| of any control as a share of its input's actuator range: 6 mK of a
20-80 degC supply, 1e-6 kg/s of a 0.01 kg/s flow (an absolute 1e-4 let a flow be 1 % wrong, and failed every graph
of an input in W, which float32 resolves only to 2.4e-4 at 2,633 W). Trained graphs agree to about 1e-6."""
REFINED_PARITY_SHARE = 1e-3
"""Largest accepted share of a refined law's controls whose difference exceeds 10 x the tolerance."""
REFINED_PARITY_MAX = 0.05
"""Largest accepted difference of one control, as a share of its range, between onnxruntime and torch for a law
with the trajectory refinement, whose mean difference must still be within the tolerance: near the optimum the
unrolled Adam steps can settle elsewhere from a rounding's difference (rarely; at most 8.5e-4 seen, on an SSM
trained 3 epochs), while an export fault would move every answer."""
PRECISIONS = ("float32", "float64")
"""What the graph computes in (its inputs and output are float32 either way)."""


class ExportError(RuntimeError):
    """The exported graph does not reproduce the torch policy (parity) or could not be written."""


class _Float32Activation(nn.Module):
    """An activation evaluated in float32 inside a float64 graph (onnxruntime has no float64 Erf for GELU)."""

    def __init__(self, activation: nn.Module) -> None:
        super().__init__()
        self.activation = activation

    def forward(self, x: Tensor) -> Tensor:
        return self.activation(x.float()).double()


class _Float64Stage(nn.Module):
    """A float64 copy of a stage of the law, between float32 tensors."""

    def __init__(self, stage: nn.Module) -> None:
        super().__init__()
        self.stage = copy.deepcopy(stage).double().eval()

    def forward(self, *tensors: Tensor) -> Tensor:
        return self.stage(*(t.double() for t in tensors)).float()


class _Float64Policy(_Float64Stage):
    """A float64 copy of a policy with float32 inputs and output: what the ONNX graph computes (the activations
    in float32, see :class:`_Float32Activation`)."""

    def __init__(self, policy: DPCPolicy) -> None:
        super().__init__(policy)
        network = self.stage.network
        for index, layer in enumerate(network):
            if not isinstance(layer, nn.Linear):
                network[index] = _Float32Activation(layer)


def _deviations(tensors: tuple[Tensor, ...], center: Tensor) -> Tensor:
    """The six policy inputs flattened and concatenated, minus the folding centre: (B, n_in)."""
    return torch.cat([t.flatten(1) for t in tensors], dim=1) - center


class _FoldedPolicy(nn.Module):
    """What the float32 graph computes: the policy with its feature normalisation folded into the first layer.

    The features are affine in the six inputs: ``features(x) = J (x - c) + features(c)`` for the inputs x
    flattened and concatenated (B, n_in) and any point c. Followed by the first layer ``W xi + b``, that is one
    layer ``(W J)(x - c) + (W features(c) + b)``, computed here once in float64. c holds the normalisation centres
    (zone temperatures: the outputs' centre; input bounds: the middle of the actuator range; disturbances: their
    centre), so that the float32 sums add deviations of a few scales rather than absolute temperatures. The graph
    shrinks from about 80 nodes to about 25.
    """

    def __init__(self, policy: DPCPolicy) -> None:
        super().__init__()
        reference = copy.deepcopy(policy).double().eval()
        n, ny, nu = policy.horizon, policy.ny, policy.nu
        self.shapes = ((policy.state_size,), (n, ny), (n, ny), (n, nu), (n, nu), (n, policy.nd))
        centres = (reference.state_center, *[reference.output_center] * 2,
                   *[reference.input_min + 0.5 * reference.input_span] * 2, reference.disturbance_center)
        center = torch.cat([c.repeat(int(np.prod(shape)) // c.numel()) for c, shape in zip(centres, self.shapes,
                                                                                            strict=True)])
        first = reference.network[0]
        with torch.no_grad():
            base = self._features(reference, center[None])  # (1, F)
            jacobian = self._features(reference, center + torch.eye(center.numel(), dtype=torch.float64)) - base
            layer = nn.Linear(center.numel(), first.out_features, dtype=torch.float64)
            layer.weight.copy_(first.weight @ jacobian.T)
            layer.bias.copy_(first.weight @ base[0] + first.bias)
        self.register_buffer("center", center.float())
        self.network = nn.Sequential(layer, *reference.network[1:]).float()
        self.output_map = copy.deepcopy(policy).float().eval()
        """Only its output map (:meth:`DPCPolicy.controls`, :meth:`DPCPolicy.share`) is used; the graph holds none of
        its weights."""

    def _features(self, policy: DPCPolicy, flat: Tensor) -> Tensor:
        parts = torch.split(flat, [int(np.prod(shape)) for shape in self.shapes], dim=1)
        return policy.features(PolicyInputs(*(p.reshape(-1, *shape) for p, shape in zip(parts, self.shapes,
                                                                                            strict=True))))

    def forward(self, *tensors: Tensor) -> Tensor:
        flat = _deviations(tensors, self.center)
        return self.output_map.controls(self.network(flat), tensors[3], tensors[4])


class _Mean(nn.Module):
    """The mean of several modules' outputs (an ensemble's graph); one module is passed through."""

    def __init__(self, modules: list[nn.Module]) -> None:
        super().__init__()
        self.parts = nn.ModuleList(modules)

    def forward(self, *tensors: Tensor) -> Tensor:
        if len(self.parts) == 1:
            return self.parts[0](*tensors)
        total = self.parts[0](*tensors)
        for part in self.parts[1:]:
            total = total + part(*tensors)
        return total / len(self.parts)


class _StackedEnsemble(nn.Module):
    """The float32 graph of an ensemble whose members have the same widths and activation: the folded members as
    one network. Their first layers side by side are one GEMM (n_in -> K h1); the other layers are
    batched matrix products over the member axis (K, B, width); the output map is affine in the sigmoid share,
    so the mean of the members' controls is the output map of their mean share. About 25 nodes for any K
    instead of K times 25."""

    def __init__(self, members: list[DPCPolicy]) -> None:
        super().__init__()
        folded = [_FoldedPolicy(member) for member in members]
        center = folded[0].center.double()
        firsts = [f.network[0] for f in folded]
        with torch.no_grad():  # each member's own centre moved into its bias: W (x - c0) + b + W (c0 - c_k)
            weight = torch.cat([layer.weight.double() for layer in firsts])
            bias = torch.cat([layer.bias.double() + layer.weight.double() @ (center - f.center.double())
                              for layer, f in zip(firsts, folded, strict=True)])
        self.register_buffer("center", center.float())
        self.first = nn.Linear(weight.shape[1], weight.shape[0])
        with torch.no_grad():
            self.first.weight.copy_(weight.float())
            self.first.bias.copy_(bias.float())
        linears = [[layer for layer in f.network if isinstance(layer, nn.Linear)][1:] for f in folded]
        self.weights = nn.ParameterList([nn.Parameter(torch.stack([ls[i].weight.T for ls in linears]).float(),
                                                      requires_grad=False) for i in range(len(linears[0]))])
        """Per later layer: (K, in, out)."""
        self.biases = nn.ParameterList([nn.Parameter(torch.stack([ls[i].bias[None] for ls in linears]).float(),
                                                     requires_grad=False) for i in range(len(linears[0]))])
        """Per later layer: (K, 1, out)."""
        self.activation = copy.deepcopy(members[0].network[1])
        self.members = len(members)
        self.output_map = folded[0].output_map

    @staticmethod
    def fits(members: list[DPCPolicy]) -> bool:
        """Whether ``members`` can be stacked: equal widths and activation."""
        first = members[0]
        return all((m.hidden, m.activation) == (first.hidden, first.activation) for m in members)

    def forward(self, *tensors: Tensor) -> Tensor:
        flat = _deviations(tensors, self.center)
        hidden = self.activation(self.first(flat))  # (B, K h1)
        hidden = hidden.reshape(hidden.shape[0], self.members, -1).transpose(0, 1)  # (K, B, h1)
        for index, (weight, bias) in enumerate(zip(self.weights, self.biases, strict=True)):
            hidden = torch.matmul(hidden, weight) + bias
            if index < len(self.weights) - 1:
                hidden = self.activation(hidden)
        share = self.output_map.share(hidden.reshape(-1, hidden.shape[-1]))  # (K B, N, nu)
        share = share.reshape(self.members, -1, *share.shape[1:]).mean(dim=0)
        return self.output_map.between(share, tensors[3], tensors[4])


class ServedLaw(nn.Module):
    """The whole served law: ``policy(observer(past window), bounds, forecast)``, then the ``refinement`` of that
    trajectory from the same state (:class:`training.refinement.TrajectoryRefinement`), and beside it the
    refinement of ``previous_controls`` where that is given (NaN: none), kept where it ends no worse; without a
    refinement ``previous_controls`` is not used. Arguments in the order of
    ``service.model_contract.INPUT_TENSORS``, controls (B, N, nu)."""

    def __init__(self, observer: StateObserver, policy: nn.Module, refinement: TrajectoryRefinement | None = None
                 ) -> None:
        super().__init__()
        self.observer, self.policy, self.refinement = observer, policy, refinement

    def forward(self, past_outputs: Tensor, past_inputs: Tensor, past_disturbances: Tensor, output_lower: Tensor,
                output_upper: Tensor, input_lower: Tensor, input_upper: Tensor, disturbance_forecast: Tensor,
                previous_controls: Tensor) -> Tensor:
        state = self.observer(past_outputs, past_inputs, past_disturbances)
        bounds_and_forecast = (output_lower, output_upper, input_lower, input_upper, disturbance_forecast)
        controls = self.policy(state, *bounds_and_forecast)
        if self.refinement is None:  # the graph keeps the contract's input, unused: NaN or not, the policy's answer
            return torch.where(torch.isnan(previous_controls), controls, controls)
        return self.refinement(state, *bounds_and_forecast, controls, previous_controls)


def _graph_module(policy: DPCPolicy | PolicyEnsemble, precision: str) -> nn.Module:
    """The module the graph of ``precision`` computes (``ValueError`` listing ``PRECISIONS`` if unknown)."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {list(PRECISIONS)}, got {precision!r}")
    members = members_of(policy)
    if precision == "float64":
        return _Mean([_Float64Policy(member) for member in members]).eval()
    if len(members) > 1 and _StackedEnsemble.fits(members):
        return _StackedEnsemble(members).eval()
    return _Mean([_FoldedPolicy(member) for member in members]).eval()


def _refining(refinement: TrajectoryRefinement | None) -> TrajectoryRefinement | None:
    """``refinement``, or None if there is none or it has 0 iterations (which changes nothing)."""
    return None if refinement is None or refinement.iterations == 0 else refinement


def _refinement_in(refinement: TrajectoryRefinement | None, precision: str) -> nn.Module | None:
    """The refinement computing in ``precision`` (float32 inputs and output either way), or None (also for one of
    0 iterations)."""
    refinement = _refining(refinement)
    if refinement is None:
        return None
    if precision == "float32":
        return refinement
    return _Float64Stage(refinement)


def _reference_module(policy: DPCPolicy | PolicyEnsemble, precision: str) -> nn.Module:
    """What parity compares the graph of ``precision`` with: the policy itself (an ensemble's own mean), in float32,
    or in float64 with the float64 graph's float32 activations (so the float32 check covers the folding and the
    stacking too)."""
    if precision == "float64":
        return _Mean([_Float64Policy(member) for member in members_of(policy)]).eval()
    return copy.deepcopy(policy).float().eval()


def policy_metadata(policy: DPCPolicy | PolicyEnsemble, *, observer: StateObserver, dataset: Dataset,
                    ssm_sha256: str, training_settings: Mapping[str, Any],
                    model_version: str | None = None,
                    refinement: TrajectoryRefinement | None = None) -> dict[str, Any]:
    """The contract values of ``policy`` behind ``observer``: dimensions, names and units from ``dataset``, the
    default of left-out past inputs (the mean input applied over the train split), the SSM's weights hash and the
    training settings. ``model_version`` defaults to ``"dpc-"`` + the first 12 hex digits of the sha256 of the
    policy's parameters (deterministic for a given training) and of the ``refinement``'s settings when given.
    Raises ``ValueError`` if the policy was trained for other input limits than ``dataset`` states (the service
    would clip and default to the wrong ones)."""
    for member in members_of(policy):
        trained_min = member.input_min.numpy().astype(np.float64)
        trained_max = trained_min + member.input_span.numpy().astype(np.float64)
        if not (np.allclose(trained_min, dataset.input_min, rtol=1e-5, atol=1e-5)
                and np.allclose(trained_max, dataset.input_max, rtol=1e-5, atol=1e-5)):
            raise ValueError(f"policy_metadata: the policy was trained for input limits {trained_min.tolist()} to "
                             f"{trained_max.tolist()}, the dataset states {dataset.input_min.tolist()} to "
                             f"{dataset.input_max.tolist()}; expected the dataset it was trained on")
    if model_version is None:
        digest = hashlib.sha256()
        for name, tensor in sorted(policy.state_dict().items()):
            digest.update(name.encode())
            digest.update(tensor.detach().cpu().numpy().astype(np.float32).tobytes())
        if refinement is not None:  # the same policy refined otherwise is another law
            digest.update(f"refinement {refinement.iterations} {refinement.step!r} {refinement.warm_step!r} "
                          f"{refinement.cold_passes} {refinement.margin!r}".encode())
        model_version = "dpc-" + digest.hexdigest()[:12]
    refining = _refining(refinement)
    return {
        "dpc_schema_version": SCHEMA_VERSION,
        "model_version": model_version,
        "ssm_sha256": ssm_sha256,
        "past_window": observer.past_window,
        "horizon": policy.horizon,
        "ny": policy.ny,
        "nu": policy.nu,
        "nd": policy.nd,
        "sampling_time_s": float(dataset.sampling_time_s),
        "output_names": list(dataset.output_names),
        "output_units": list(dataset.output_units),
        "input_names": list(dataset.input_names),
        "input_units": list(dataset.input_units),
        "input_min": [float(v) for v in dataset.input_min],
        "input_max": [float(v) for v in dataset.input_max],
        "past_input_default": [float(v) for v in dataset.u[slice(*dataset.split["train"])].mean(axis=0)],
        "cold_start_passes": 1 if refining is None else refining.cold_passes,
        "disturbance_names": list(dataset.disturbance_names),
        "disturbance_units": list(dataset.disturbance_units),
        "training_settings": dict(training_settings),
    }


def export_policy(policy: DPCPolicy | PolicyEnsemble, path: Path, *, observer: StateObserver,
                  metadata: Mapping[str, Any], precision: str = "float32",
                  refinement: TrajectoryRefinement | None = None) -> None:
    """Write ``policy`` behind ``observer`` (:class:`ServedLaw`) as an ONNX graph computing in ``precision`` with
    ``metadata`` (see :func:`policy_metadata`) to ``path``.

    Raises :class:`service.model_contract.MetadataError` naming an incomplete or inconsistent metadata key, and
    ``ValueError`` if the metadata's dimensions are not the policy's.
    """
    props = encode_metadata(metadata)
    for key, value in (("past_window", observer.past_window), ("horizon", policy.horizon), ("ny", policy.ny),
                       ("nu", policy.nu), ("nd", policy.nd)):
        if int(props[key]) != value:
            raise ValueError(f"metadata {key!r} is {props[key]}, expected the served law's {value}")
    graph = ServedLaw(observer, _graph_module(policy, precision), _refinement_in(refinement, precision)).eval()
    example = random_contract_inputs(policy, observer, 2, rng=np.random.default_rng(0))
    dynamic = {name: {0: "batch"} for name in (*INPUT_TENSORS, OUTPUT_TENSOR)}
    buffer = io.BytesIO()
    with warnings.catch_warnings():
        # torch 2.13 marks the TorchScript exporter deprecated; the torch.export-based one needs onnxscript, an
        # extra dependency that buys nothing for a plain MLP
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(graph, example, buffer, input_names=list(INPUT_TENSORS), output_names=[OUTPUT_TENSOR],
                          dynamic_axes=dynamic, opset_version=OPSET, dynamo=False)
    model = onnx.load_from_string(buffer.getvalue())
    # the exporter names the broadcast output's static dims symbolically; the contract fixes them to (N, nu)
    output_dims = model.graph.output[0].type.tensor_type.shape.dim
    for dim, size in zip(output_dims[1:], (policy.horizon, policy.nu), strict=True):
        dim.Clear()
        dim.dim_value = size
    for key, value in props.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    model.producer_name = "dpc-buildings training.export"
    onnx.checker.check_model(model, full_check=True)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(path))


def random_contract_inputs(policy: DPCPolicy | PolicyEnsemble, observer: StateObserver, size: int, *,
                           rng: np.random.Generator) -> tuple[Tensor, ...]:
    """``size`` random, physically plausible sets of the contract's tensors (float32, ``INPUT_TENSORS`` order):
    zone temperatures and disturbances within +-3 of the policy's normalisation scales around its centres
    (temperatures at least +-5 K, so that a zone whose training data hardly varied is still checked at the offsets
    a building meets; a past window drifts from one level to another), inputs anywhere in the actuator range,
    lower <= upper for every bound; ``previous_controls`` NaN (none) for every other set, else a trajectory near a
    random level of each input, partly outside the input bounds (the graph clips it in)."""
    p, n, ny, nu, nd = observer.past_window, policy.horizon, policy.ny, policy.nu, policy.nd
    y_c, y_s = policy.output_center.numpy(), np.maximum(policy.output_scale.numpy(), 5.0 / 3.0)
    d_c, d_s = policy.disturbance_center.numpy(), policy.disturbance_scale.numpy()
    u_min, span = policy.input_min.numpy(), policy.input_span.numpy()
    ramp = np.linspace(0.0, 1.0, p)[None, :, None]
    first, last = (y_c + y_s * rng.uniform(-3, 3, size=(size, 1, ny)) for _ in range(2))
    past = first + (last - first) * ramp + 0.1 * rng.normal(size=(size, p, ny))
    past_inputs = u_min + span * rng.uniform(0.0, 1.0, size=(size, p, nu))
    past_disturbances = d_c + d_s * rng.uniform(-3, 3, size=(size, p, nd))
    lower = y_c + y_s * rng.uniform(-3, 2, size=(size, n, ny))
    upper = lower + y_s * rng.uniform(0.1, 2, size=(size, n, ny))
    input_lower = u_min + span * rng.uniform(0.0, 0.45, size=(size, n, nu))
    input_upper = u_min + span * rng.uniform(0.55, 1.0, size=(size, n, nu))
    forecast = d_c + d_s * rng.uniform(-3, 3, size=(size, n, nd))
    previous = u_min + span * np.clip(rng.uniform(0.0, 1.0, size=(size, 1, nu))
                                      + 0.05 * rng.normal(size=(size, n, nu)), 0.0, 1.0)
    previous[::2] = np.nan
    arrays = (past, past_inputs, past_disturbances, lower, upper, input_lower, input_upper, forecast, previous)
    return tuple(torch.as_tensor(a, dtype=torch.float32) for a in arrays)


def check_parity(policy: DPCPolicy | PolicyEnsemble, path: Path, *, observer: StateObserver, samples: int = 1000,
                 seed: int = 0, tolerance: float = PARITY_TOLERANCE, precision: str = "float32",
                 refinement: TrajectoryRefinement | None = None) -> float:
    """Max |onnxruntime - torch| / actuator range over ``samples`` random contract inputs (see
    :data:`PARITY_TOLERANCE`), torch computing the served law (observer, then the policy in ``precision``,
    unfolded, then ``refinement`` if given; output rounded to float32); raises :class:`ExportError` if it exceeds
    ``tolerance`` (with a refinement: if the mean exceeds it, more than :data:`REFINED_PARITY_SHARE` of the controls
    exceed 10 x it, or the max exceeds :data:`REFINED_PARITY_MAX`) or the graph's output has another shape than the
    policy's. Returns the max."""
    inputs = random_contract_inputs(policy, observer, samples, rng=np.random.default_rng(seed))
    with torch.no_grad():
        expected = ServedLaw(observer, _reference_module(policy, precision),
                             _refinement_in(refinement, precision))(*inputs).float().numpy()
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    feed = {name: tensor.numpy() for name, tensor in zip(INPUT_TENSORS, inputs, strict=True)}
    (actual,) = session.run([OUTPUT_TENSOR], feed)
    if actual.shape != expected.shape:
        raise ExportError(f"{path}: ONNX output {OUTPUT_TENSOR!r} has shape {actual.shape}, expected "
                          f"{expected.shape}")
    differences = np.abs(actual - expected) / policy.input_span.numpy()  # spans (nu,) > 0
    if refinement is not None:
        mean, largest = float(differences.mean()), float(differences.max())
        beyond = float((differences > 10 * tolerance).mean())
        if not (mean <= tolerance and beyond <= REFINED_PARITY_SHARE and largest <= REFINED_PARITY_MAX):
            raise ExportError(f"{path}: |onnxruntime - torch| / input range of the refined law is {mean:.3g} on "
                              f"average, above {10 * tolerance:g} for {beyond:.3g} of the controls and {largest:.3g} "
                              f"at most on {samples} random contract inputs, expected <= {tolerance:g}, <= "
                              f"{REFINED_PARITY_SHARE:g} and <= {REFINED_PARITY_MAX:g}")
        return largest
    difference = float(differences.max())
    if not difference <= tolerance:
        raise ExportError(f"{path}: max |onnxruntime - torch| / input range = {difference:.3g} on {samples} random "
                          f"contract inputs, expected <= {tolerance:g}")
    return difference


def export_checked(policy: DPCPolicy | PolicyEnsemble, path: Path, *, observer: StateObserver,
                   metadata: Mapping[str, Any], samples: int = 1000, seed: int = 0,
                   tolerance: float = PARITY_TOLERANCE,
                   refinement: TrajectoryRefinement | None = None) -> tuple[str, float]:
    """Export in float32 and check parity; if that misses ``tolerance``, export in float64 instead and check again.

    Parity is checked on the law without its ``refinement`` first (that check chooses the precision), then, when
    given, on the whole law in that precision (see :func:`check_parity`). The graph is written and checked beside
    ``path`` under a name the service does not load (``.NAME.partial``) and moved onto ``path`` only once it passed,
    in one rename: a service reloading from that directory never sees a half-written or failing graph, and a failed
    export leaves the previous file as it was.

    Returns (precision written, max |onnxruntime - torch| of the law without its refinement); raises
    :class:`ExportError` if float64 misses too, or the refined graph misses its check.
    """
    path = Path(path)
    partial = path.with_name(f".{path.name}.partial")
    try:
        export_policy(policy, partial, observer=observer, metadata=metadata, precision="float32")
        try:
            result = "float32", check_parity(policy, partial, observer=observer, samples=samples, seed=seed,
                                             tolerance=tolerance, precision="float32")
        except ExportError:
            export_policy(policy, partial, observer=observer, metadata=metadata, precision="float64")
            result = "float64", check_parity(policy, partial, observer=observer, samples=samples, seed=seed,
                                             tolerance=tolerance, precision="float64")
        if refinement is not None:
            export_policy(policy, partial, observer=observer, metadata=metadata, precision=result[0],
                          refinement=refinement)
            check_parity(policy, partial, observer=observer, samples=samples, seed=seed, tolerance=tolerance,
                         precision=result[0], refinement=refinement)
        os.replace(partial, path)
        return result
    finally:
        partial.unlink(missing_ok=True)
