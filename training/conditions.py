"""Operating conditions of a simulated year, stored with the feeder's model folder.

A year is fixed by its conditions: the load source and variability, the substation
voltage, the controls, the PV and the seed. They live in ``DIR/conditions.json``; the
first ``dsse simulate DIR`` that is given any of them writes the file, and every later run
reads it, so ``dsse simulate DIR`` repeats the same year without flags. A folder without
the file simulates in the laboratory setting (:meth:`Conditions.lab`): the source held at
the feeder's own Vsource ``pu``, every control off, no PV, BDEW loads.

Two presets:

- ``lab`` (the paper's setting): as above.
- ``field`` (as a utility runs the feeder): the Vsource ``pu`` follows a daily shape plus
  slow drift over 0.95-1.05 p.u., regulator/LTC and capacitor controls act, PV at 30% of
  the peak load follows clear-sky irradiance times a cloud variation, and loads that carry
  their own OpenDSS loadshape follow it.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

from grid.errors import DsseError

CONDITIONS_FILE = "conditions.json"
FORMAT = "dsse-conditions/1"
LOAD_SOURCES = ("bdew", "feeder")
SOURCE_MODES = ("fixed", "profile")
CONTROL_MODES = ("off", "static")
PRESETS = ("lab", "field")


@dataclass(frozen=True)
class Conditions:
    """How a year is simulated.

    Attributes:
        seed: seed of the load profiles, the source drift and the clouds.
        sigma: standard deviation of each load's multiplicative variation (0.25 = 25%).
        loads: ``bdew`` (demandlib standard profiles for every load) or ``feeder`` (each
            load that has an OpenDSS ``yearly``/``daily`` loadshape follows it, resampled
            to 15 minutes; the others take BDEW profiles).
        source: ``fixed`` (the Vsource ``pu`` the feeder's file sets) or ``profile``.
        source_min_pu: lower edge of the source band (``profile``).
        source_max_pu: upper edge of the source band (``profile``).
        source_daily_share: weight of the daily shape against the drift (0..1).
        source_drift_tau_hours: correlation time of the slow drift.
        controls: ``off`` (taps and capacitors stay as compiled) or ``static`` (OpenDSS
            ControlMode=Static in every step: RegControls and CapControls act until
            settled, and their taps and states carry over to the next step).
        pv_share: PV capacity at 1 kW/m² as a share of the year's peak feeder load
            (0 = no PV: the feeder's own PVSystems are left as compiled).
        latitude_deg: PV site latitude.
        longitude_deg: PV site longitude.
        altitude_m: PV site altitude.
        timezone: time zone of the load profiles' clock (a fixed offset: no DST jumps).
        pv_tilt_deg: panel tilt.
        pv_azimuth_deg: panel azimuth (180 = south).
        clouds: multiply clear-sky irradiance by a seeded cloud variation.
    """

    seed: int = 0
    sigma: float = 0.25
    loads: str = "bdew"
    source: str = "fixed"
    source_min_pu: float = 0.95
    source_max_pu: float = 1.05
    source_daily_share: float = 0.5
    source_drift_tau_hours: float = 48.0
    controls: str = "off"
    pv_share: float = 0.0
    latitude_deg: float = 51.3
    longitude_deg: float = 9.5
    altitude_m: float = 200.0
    timezone: str = "Etc/GMT-1"
    pv_tilt_deg: float = 30.0
    pv_azimuth_deg: float = 180.0
    clouds: bool = True

    @classmethod
    def lab(cls, **over: Any) -> Conditions:
        """The laboratory setting (the paper's): fixed source, controls off, no PV."""
        return cls(**over).validated()

    @classmethod
    def field(cls, **over: Any) -> Conditions:
        """A utility's setting: moving source, controls acting, PV at 30% of peak load."""
        base = {"loads": "feeder", "source": "profile", "controls": "static", "pv_share": 0.3}
        return cls(**{**base, **over}).validated()

    @classmethod
    def preset(cls, name: str, **over: Any) -> Conditions:
        """A preset by name (``lab`` or ``field``) with fields overridden."""
        if name not in PRESETS:
            raise DsseError(f"conditions preset '{name}' is not one of {', '.join(PRESETS)}")
        return cls.lab(**over) if name == "lab" else cls.field(**over)

    def profile_config(self) -> Any:
        """The load-profile settings of these conditions (seed and variability)."""
        from training.profiles import ProfileConfig

        return ProfileConfig(seed=self.seed, sigma=self.sigma)

    @property
    def is_lab(self) -> bool:
        """True when the year is simulated exactly as the laboratory setting does."""
        return (self.source == "fixed" and self.controls == "off" and self.pv_share == 0
                and self.loads == "bdew")

    def with_overrides(self, **over: Any) -> Conditions:
        """A copy with the given fields replaced (None values are ignored)."""
        return replace(self, **{k: v for k, v in over.items() if v is not None}).validated()

    def problems(self) -> list[str]:
        """Every inconsistency of the settings (empty when they are usable)."""
        out: list[str] = []
        if self.loads not in LOAD_SOURCES:
            out.append(f"loads '{self.loads}' is not one of {', '.join(LOAD_SOURCES)}")
        if self.source not in SOURCE_MODES:
            out.append(f"source '{self.source}' is not one of {', '.join(SOURCE_MODES)}")
        if self.controls not in CONTROL_MODES:
            out.append(f"controls '{self.controls}' is not one of {', '.join(CONTROL_MODES)}")
        if not 0.5 < self.source_min_pu <= self.source_max_pu < 1.5:
            out.append(f"source band {self.source_min_pu}..{self.source_max_pu} p.u. must satisfy "
                       "0.5 < min <= max < 1.5")
        if not 0.0 <= self.source_daily_share <= 1.0:
            out.append(f"source_daily_share {self.source_daily_share} must be in 0..1")
        if self.source_drift_tau_hours <= 0:
            out.append(f"source_drift_tau_hours {self.source_drift_tau_hours} must be positive")
        if not 0.0 <= self.pv_share <= 5.0:
            out.append(f"pv_share {self.pv_share} must be in 0..5")
        if not -90 <= self.latitude_deg <= 90:
            out.append(f"latitude_deg {self.latitude_deg} must be in -90..90")
        if not -180 <= self.longitude_deg <= 180:
            out.append(f"longitude_deg {self.longitude_deg} must be in -180..180")
        if self.sigma < 0:
            out.append(f"sigma {self.sigma} must not be negative")
        return out

    def validated(self) -> Conditions:
        """Self, after checking every field.

        Raises:
            DsseError: one or more fields are unusable (all are named).
        """
        bad = self.problems()
        if bad:
            raise DsseError("simulation conditions: " + "; ".join(bad))
        return self

    def to_json(self) -> dict[str, Any]:
        """The ``conditions.json`` document."""
        return {"format": FORMAT, **asdict(self)}

    @classmethod
    def from_json(cls, doc: dict[str, Any], where: str = "conditions") -> Conditions:
        """Read a ``conditions.json`` document.

        Raises:
            DsseError: unknown keys, wrong types or unusable values (all are named).
        """
        known = {f.name: f for f in fields(cls)}
        bad = [f"unknown key '{k}'" for k in doc if k not in known and k != "format"]
        if doc.get("format", FORMAT) != FORMAT:
            bad.append(f"format '{doc.get('format')}' is not {FORMAT}")
        values: dict[str, Any] = {}
        for k, f in known.items():
            if k not in doc:
                continue
            v = doc[k]
            want = {"int": int, "float": (int, float), "str": str, "bool": bool}[str(f.type)]
            if (isinstance(v, bool) and f.type != "bool") or not isinstance(v, want):
                bad.append(f"{k} must be a {f.type}, got {v!r}")
                continue
            values[k] = float(v) if f.type == "float" else v
        if not bad:
            bad = cls(**values).problems()
        if bad:
            raise DsseError(f"{where}: " + "; ".join(bad))
        return cls(**values)


def load_conditions(model_dir: str | Path) -> Conditions | None:
    """The conditions stored in ``model_dir/conditions.json``; None when there are none.

    Raises:
        DsseError: the file is not valid JSON or holds unusable conditions.
    """
    p = Path(model_dir) / CONDITIONS_FILE
    if not p.is_file():
        return None
    try:
        doc = json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise DsseError(f"{p}: not valid JSON ({exc})") from exc
    if not isinstance(doc, dict):
        raise DsseError(f"{p}: expected a JSON object")
    return Conditions.from_json(doc, where=str(p))


def save_conditions(model_dir: str | Path, conditions: Conditions) -> Path:
    """Write ``model_dir/conditions.json``; returns its path."""
    p = Path(model_dir) / CONDITIONS_FILE
    p.write_text(json.dumps(conditions.to_json(), indent=1) + "\n")
    return p


def resolve_conditions(model_dir: str | Path, preset: str | None = None, **over: Any
                       ) -> tuple[Conditions, bool]:
    """The conditions a run uses: stored (or lab), or the preset, with flags applied.

    Args:
        model_dir: the model folder.
        preset: ``lab`` or ``field`` to start from that preset instead of the stored ones.
        **over: fields to override (None = keep).

    Returns:
        The conditions and whether they differ from what the folder stores (so that the
        caller rewrites ``conditions.json``).
    """
    stored = load_conditions(model_dir)
    base = Conditions.preset(preset) if preset else (stored or Conditions.lab())
    cond = base.with_overrides(**over)
    return cond, cond != stored
