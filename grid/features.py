"""Neural-network inputs from measurements: one encoding shared by training and serving.

Each measurement of a plan gives *features*: phasors as rectangular parts (so angles
never wrap), powers as P and Q, magnitudes as they are, tap positions and capacitor and
switch states as their numbers; zero injections give none (they are constants). A
missing measurement's features take a default (the training mean) and its *indicator*
feature is 1. The input vector is ``[features..., indicators...]``.

The normalisation (means and scales) is baked into the ONNX graph, so this module only
builds the raw vector; ``manifest.json`` records the layout.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from grid.measurements import CHANNELS, Measurement, MeasurementPlan

FEATURES: dict[str, tuple[str, ...]] = {
    "voltage_phasor": ("v_re_pu", "v_im_pu"),
    "current_phasor": ("i_re_a", "i_im_a"),
    "power": ("p_kw", "q_kvar"),
    "voltage_magnitude": ("vm_pu",),
    "zero_injection": (),
    "tap_position": ("tap",),
    "capacitor_state": ("closed",),
    "switch_state": ("closed",),
}


def channels_to_features(kind: str, values: np.ndarray) -> np.ndarray:
    """Features of one kind from its channel values; ``values`` is (..., channels)."""
    if kind in ("voltage_phasor", "current_phasor"):
        mag, ang = values[..., 0], np.radians(values[..., 1])
        return np.stack([mag * np.cos(ang), mag * np.sin(ang)], axis=-1)
    return values


@dataclass(frozen=True)
class InputLayout:
    """The order and defaults of a model's input vector.

    Attributes:
        ids: measurement ids that feed the model, in order.
        kinds: their kinds.
        features: (measurement id, feature name) per feature column.
        defaults: value used for each feature when its measurement is missing.
        buses: bus of each measurement (for the input mask).
    """

    ids: tuple[str, ...]
    kinds: tuple[str, ...]
    features: tuple[tuple[str, str], ...]
    defaults: np.ndarray
    buses: tuple[str, ...]

    @property
    def n_features(self) -> int:
        """Feature columns (without indicators)."""
        return len(self.features)

    @property
    def size(self) -> int:
        """Length of the input vector: features then one indicator per measurement."""
        return len(self.features) + len(self.ids)

    @classmethod
    def from_plan(cls, plan: MeasurementPlan, defaults: np.ndarray | None = None) -> InputLayout:
        """The layout of every plan measurement that has features."""
        ms = [m for m in plan.measurements if FEATURES[m.kind]]
        feats = tuple((m.id, f) for m in ms for f in FEATURES[m.kind])
        d = np.zeros(len(feats)) if defaults is None else np.asarray(defaults, dtype=float)
        return cls(ids=tuple(m.id for m in ms), kinds=tuple(m.kind for m in ms),
                   features=feats, defaults=d, buses=tuple(m.bus for m in ms))

    @classmethod
    def from_manifest(cls, inputs: Sequence[Mapping[str, Any]]) -> InputLayout:
        """The layout recorded in ``manifest.json``'s ``inputs`` list."""
        ids: list[str] = []
        kinds: list[str] = []
        buses: list[str] = []
        feats: list[tuple[str, str]] = []
        defaults: list[float] = []
        for item in inputs:
            ids.append(item["id"])
            kinds.append(item["type"])
            buses.append(item["bus"])
            for f, d in zip(item["features"], item["defaults"], strict=True):
                feats.append((item["id"], f))
                defaults.append(float(d))
        return cls(tuple(ids), tuple(kinds), tuple(feats), np.asarray(defaults), tuple(buses))

    def to_manifest(self, plan: MeasurementPlan, means: np.ndarray | None = None,
                    stds: np.ndarray | None = None) -> list[dict[str, Any]]:
        """The ``inputs`` list for ``manifest.json``."""
        by_id = plan.by_id()
        out = []
        k = 0
        for mid, kind, bus in zip(self.ids, self.kinds, self.buses, strict=True):
            n = len(FEATURES[kind])
            m = by_id[mid]
            item: dict[str, Any] = {
                "id": mid, "type": kind, "bus": bus, "features": list(FEATURES[kind]),
                "defaults": [float(x) for x in self.defaults[k:k + n]],
            }
            if m.phase:
                item["phase"] = m.phase
            if m.element:
                item["load" if kind == "power" else "element"] = m.element
            if means is not None and stds is not None:
                item["mean"] = [float(x) for x in means[k:k + n]]
                item["std"] = [float(x) for x in stds[k:k + n]]
            out.append(item)
            k += n
        return out

    def encode_channels(self, plan: MeasurementPlan, values: np.ndarray,
                        present: np.ndarray | None = None) -> np.ndarray:
        """Input vectors from plan-ordered channel values (many steps at once).

        Args:
            plan: the plan the values follow.
            values: (steps, channels) as :meth:`MeasurementPlan.sample` gives.
            present: (steps, measurements-in-layout) bool; all present when None.

        Returns:
            (steps, size) float32 input vectors.
        """
        v = np.atleast_2d(values)
        steps = v.shape[0]
        pos = {}
        k = 0
        for m in plan.measurements:
            pos[m.id] = (k, m.kind)
            k += len(m.channels)
        cols = []
        for mid in self.ids:
            start, kind = pos[mid]
            n = len(CHANNELS[kind])
            cols.append(channels_to_features(kind, v[:, start:start + n]))
        x = np.concatenate(cols, axis=1) if cols else np.zeros((steps, 0))
        ind = np.zeros((steps, len(self.ids)))
        if present is not None:
            miss = ~np.asarray(present, dtype=bool)
            ind = miss.astype(float)
            fmiss = np.repeat(miss, [len(FEATURES[k]) for k in self.kinds], axis=1)
            x = np.where(fmiss, self.defaults[None, :], x)
        return np.concatenate([x, ind], axis=1).astype(np.float32)

    def encode(self, measurements: Sequence[Measurement]) -> tuple[np.ndarray, list[str],
                                                                   list[str]]:
        """The input vector of one snapshot's parsed measurements.

        Returns:
            (x of shape (size,), ids imputed because missing, ids not used by the model).
        """
        index = {mid: i for i, mid in enumerate(self.ids)}
        offsets = np.cumsum([0] + [len(FEATURES[k]) for k in self.kinds])
        x = self.defaults.astype(float).copy()
        ind = np.ones(len(self.ids))
        ignored: list[str] = []
        for meas in measurements:
            i = index.get(meas.id)
            if i is None or meas.kind != self.kinds[i]:
                if FEATURES[meas.kind]:
                    ignored.append(meas.id)
                continue
            f = channels_to_features(meas.kind, np.asarray(meas.values, dtype=float))
            x[offsets[i]:offsets[i + 1]] = f
            ind[i] = 0.0
        imputed = [mid for mid, flag in zip(self.ids, ind, strict=True) if flag]
        return np.concatenate([x, ind]).astype(np.float32), imputed, ignored
