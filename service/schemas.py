"""The API's documents as pydantic models.

The estimate endpoints do not validate bodies with these models (the hot path decodes
JSON and checks snapshots with the core's parser, :mod:`service.snapshot`); the models
describe the bodies in the OpenAPI schema, so they must say what the parser accepts.
Measurements may carry keys beyond those listed (the parser ignores them); snapshots
and batches may not.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

Phase = Literal["a", "b", "c"]
MethodName = Literal["auto", "p2n2", "wls"]
Sigma = Annotated[float | None, Field(gt=0, description="Standard deviation; defaults from the "
                                      "model's scenario when left out.")]


class _Measurement(BaseModel):
    model_config = ConfigDict(extra="allow")

    id: Annotated[str, Field(min_length=1, description="Unique in the snapshot.")]


class VoltagePhasorIn(_Measurement):
    """A PMU voltage phasor at a bus phase."""

    type: Literal["voltage_phasor"]
    bus: str
    phase: Phase
    vm_pu: Annotated[float, Field(ge=0)]
    va_deg: float
    sigma_vm_pu: Sigma = None
    sigma_va_deg: Sigma = None


class CurrentPhasorIn(_Measurement):
    """A PMU branch-current phasor, measured at ``bus`` on branch ``element``."""

    type: Literal["current_phasor"]
    bus: str
    phase: Phase
    element: Annotated[str, Field(description="Branch, e.g. Line.L115 (class optional).")]
    i_a: Annotated[float, Field(ge=0)]
    ia_deg: float
    sigma_i_a: Sigma = None
    sigma_ia_deg: Sigma = None


class PowerIn(_Measurement):
    """A load's active and reactive power (consumption positive)."""

    type: Literal["power"]
    load: str
    p_kw: float
    q_kvar: float
    source: Literal["smart_meter", "pseudo"] = "pseudo"
    sigma_p_kw: Sigma = None
    sigma_q_kvar: Sigma = None


class ZeroInjectionIn(_Measurement):
    """A bus with no load or generator: every node injects zero current."""

    type: Literal["zero_injection"]
    bus: str
    sigma_i_pu: Sigma = None


class VoltageMagnitudeIn(_Measurement):
    """A voltmeter at a bus phase."""

    type: Literal["voltage_magnitude"]
    bus: str
    phase: Phase
    vm_pu: Annotated[float, Field(ge=0)]
    sigma_vm_pu: Sigma = None


class TapPositionIn(_Measurement):
    """A regulator's (or tap changer's) position as SCADA telemeters it: exact, no sigma."""

    type: Literal["tap_position"]
    element: Annotated[str, Field(description="The regulator (RegControl.x) or its "
                                  "transformer (Transformer.x); class optional.")]
    tap: Annotated[int, Field(description="Steps from neutral, within the regulator's range.")]


class CapacitorStateIn(_Measurement):
    """A capacitor bank's state: closed (true/false) or its number of closed steps."""

    type: Literal["capacitor_state"]
    element: Annotated[str, Field(description="Capacitor.x; class optional.")]
    closed: Annotated[bool | int, Field(description="true/false, or closed steps "
                                        "0..num_steps.")]


class SwitchStateIn(_Measurement):
    """A switch's position."""

    type: Literal["switch_state"]
    element: Annotated[str, Field(description="The switch line, Line.x; class optional.")]
    closed: bool


MeasurementIn = Annotated[
    VoltagePhasorIn | CurrentPhasorIn | PowerIn | ZeroInjectionIn | VoltageMagnitudeIn
    | TapPositionIn | CapacitorStateIn | SwitchStateIn,
    Field(discriminator="type")]


class SnapshotIn(BaseModel):
    """A measurement snapshot, as ``dsse snapshot`` prints it."""

    model_config = ConfigDict(extra="forbid")

    measurements: Annotated[list[MeasurementIn], Field(
        min_length=1, description="At most DSSE_MAX_MEASUREMENTS (10,000 by default).")]
    method: MethodName | None = Field(
        default=None, description="Estimator; the query parameter of the same name may say it "
        "instead (both: they must agree). Default auto.")
    feeder: str | None = Field(default=None, description="When given, must be the path's feeder.")
    scenario: str | None = Field(default=None, description="Informational.")
    index: int | None = Field(default=None, description="Informational.")
    truth: dict[str, Any] | None = Field(default=None, description="Ignored (dsse snapshot "
                                         "--with-truth adds it).")


class BatchIn(BaseModel):
    """Many snapshots of one feeder, estimated together and answered in order."""

    model_config = ConfigDict(extra="forbid")

    snapshots: Annotated[list[SnapshotIn], Field(
        min_length=1, description="At most DSSE_MAX_BATCH (1,000 by default).")]
    method: MethodName | None = None


class LayoutEntryIn(BaseModel):
    """One measurement of a columnar batch, described once.

    A snapshot measurement without its values (``vm_pu``, ``p_kw``, ...: they are the
    rows' numbers).
    """

    model_config = ConfigDict(extra="allow")

    id: Annotated[str, Field(min_length=1, description="Unique in the layout.")]
    type: Literal["voltage_phasor", "current_phasor", "power", "zero_injection",
                  "voltage_magnitude", "tap_position", "capacitor_state", "switch_state"]
    bus: str | None = Field(default=None, description="All but power measurements.")
    phase: Phase | None = Field(default=None, description="Phasors and magnitudes.")
    element: str | None = Field(default=None, description="Current phasors: the branch; "
                                "tap, capacitor and switch states: the element.")
    load: str | None = Field(default=None, description="Power measurements: the load.")
    source: Literal["smart_meter", "pseudo"] | None = Field(
        default=None, description="Power measurements; pseudo when left out.")


class ColumnarBatchIn(BaseModel):
    """Many snapshots of one measurement layout: the measurements once, numbers as rows.

    Each row of ``values`` holds every measurement's channel values in layout order (a
    voltage phasor ``vm_pu, va_deg``; a current phasor ``i_a, ia_deg``; a power ``p_kw,
    q_kvar``; a voltage magnitude ``vm_pu``; a zero injection none). Sigmas come from
    ``sigmas`` (same shape), else from sigma keys of the layout (then the same for every
    row), else from the model's scenario as for a snapshot without them.
    """

    model_config = ConfigDict(extra="forbid")

    layout: Annotated[list[LayoutEntryIn], Field(
        min_length=1, description="At most DSSE_MAX_MEASUREMENTS measurements.")]
    values: Annotated[list[list[float]], Field(
        min_length=1, description="One row per snapshot, at most DSSE_MAX_BATCH.")]
    sigmas: list[list[Annotated[float, Field(gt=0)]]] | None = Field(
        default=None, description="The sigma of every value, same shape as values.")
    method: MethodName | None = None


class NodeOut(BaseModel):
    """A node: bus and phase."""

    bus: str
    phase: Phase


class VoltageOut(BaseModel):
    """One node's estimated voltage."""

    bus: str
    phase: Phase
    vm_pu: float | None
    va_deg: float | None
    sigma_vm_pu: float | None
    sigma_va_deg: float | None


class WlsOut(BaseModel):
    """What a WLS run reports besides the state."""

    iterations: int
    objective: float | None
    degrees_of_freedom: int
    chi2_threshold: float | None
    chi2_passed: bool
    largest_normalized_residual: float | None
    largest_residual_id: str | None
    bad_data_removed: list[str]
    converged: bool


class ModelOut(BaseModel):
    """The neural model's identity."""

    arch: str
    version: str | int | None
    sha256: str
    scenario: str
    plans: list[str] | None = Field(None, description="Where the feeder has a model per "
                                    "measurement plan: every plan served.")
    choice: str | None = Field(None, description="Where the feeder has a model per plan: "
                               "why this one answered the snapshot.")


class WarningOut(BaseModel):
    """What limits an answer's trust (``code``, ``message`` and the code's fields)."""

    model_config = ConfigDict(extra="allow")

    code: Literal["input_out_of_range", "wls_chi2_failed", "estimates_disagree",
                  "uncalibrated", "no_sigmas"] = Field(
        description="input_out_of_range: an input outside the model's training range (with "
        "input, feature, value, range [lo, hi], excess_sigmas: training standard deviations "
        "beyond it), the sigmas widened; wls_chi2_failed: WLS's chi-square test failed (with "
        "objective, threshold); estimates_disagree: auto's P2N2 and WLS differ by more than "
        "4 combined sigmas (median over nodes; with median_z), WLS answered; uncalibrated: "
        "the model has no calibration, no sigmas; no_sigmas: WLS could not compute node "
        "standard deviations for this snapshot (the message says why).")
    message: str


class EstimateOut(BaseModel):
    """Every node's voltage phasor and how it was obtained (same as ``dsse estimate``)."""

    feeder: str
    method_used: Literal["p2n2", "wls", "p2n2+wls"] = Field(
        description="p2n2+wls: auto combined both node by node by inverse variance.")
    observable: bool | None = Field(description="Whether the snapshot made the feeder "
                                    "observable; null where not checked (p2n2 asked for).")
    reason: str = Field(description="Why this method answered.")
    voltages: list[VoltageOut]
    wls: WlsOut | None
    model: ModelOut | None
    imputed: list[str] = Field(description="Model inputs missing from the snapshot, filled "
                               "with their training defaults.")
    ignored: list[str] = Field(description="Measurements the model does not use.")
    warnings: list[WarningOut] = Field(description="What limits this answer's trust; an "
                                       "answer without sigmas always has one.")
    elapsed_ms: float


class BatchOut(BaseModel):
    """The estimates of a batch, in the order of its snapshots."""

    feeder: str
    estimates: list[EstimateOut]
    elapsed_ms: float


class ColumnarBatchOut(BaseModel):
    """The estimates of a columnar batch: one entry per row in every list.

    Row ``k`` of each list is what the single estimate of snapshot ``k`` gives; the
    voltages are matrices (rows: snapshots, columns: ``nodes``).
    """

    feeder: str
    nodes: list[NodeOut]
    method_used: list[Literal["p2n2", "wls", "p2n2+wls"]]
    observable: list[bool | None]
    reason: list[str]
    vm_pu: list[list[float | None]]
    va_deg: list[list[float | None]]
    sigma_vm_pu: list[list[float | None] | None]
    sigma_va_deg: list[list[float | None] | None]
    wls: list[WlsOut | None]
    model: list[ModelOut | None]
    imputed: list[list[str]]
    ignored: list[list[str]]
    warnings: list[list[WarningOut]]
    elapsed_ms: float


class ErrorDetail(BaseModel):
    """What went wrong."""

    code: str = Field(description="Stable machine-readable code, e.g. invalid_measurement.")
    message: str
    details: list[str] = Field(description="One line per problem (for not_observable: the "
                               "nodes).")


class ErrorOut(BaseModel):
    """Every 4xx and 5xx answer."""

    error: ErrorDetail


class FeederStatus(BaseModel):
    """A feeder and what it can be asked."""

    name: str
    available: bool
    methods: list[MethodName]
    reason: str | None = Field(description="Why it is unavailable or lacks a method.")


class FeederList(BaseModel):
    """The feeders served."""

    feeders: list[FeederStatus]


class PmuOut(BaseModel):
    """A PMU: its bus and the branches whose currents it measures."""

    bus: str
    branches: list[str]


class PlannedMeasurementOut(BaseModel):
    """A measurement of the model's plan, with its default accuracy."""

    model_config = ConfigDict(extra="allow")

    id: str
    type: str
    bus: str
    phase: Phase | None = None
    load: str | None = None
    element: str | None = None
    source: str | None = None
    channels: list[str]
    rel_sigma: float
    angle_sigma_deg: float | None = None


class FeederDetail(FeederStatus):
    """A feeder's buses, nodes, PMUs and measurement plan."""

    buses: list[str]
    nodes: list[str]
    source_bus: str
    pmus: list[PmuOut]
    model: ModelOut | None
    scenario: str | None = Field(description="Scenario of the plan (the model's).")
    measurement_plan: list[PlannedMeasurementOut]


class Health(BaseModel):
    """Liveness."""

    status: Literal["ok"]


class Readiness(BaseModel):
    """Readiness: at least one feeder can be estimated."""

    status: Literal["ready", "not ready"]
    feeders: list[FeederStatus]
    reasons: list[str]
