"""The latest estimate of every feeder, kept in memory for the operator's page.

The estimate routes call :meth:`LatestEstimates.record` with the answer they just made:
one reference per feeder is kept (the newest replaces the older, so the store holds at
most one estimate per feeder served), with a sequence number and the time it arrived.
Nothing is serialised then: the JSON is made when a page first asks for it, once per
estimate, whatever the number of pages watching.

Recording is a tuple and a dictionary assignment (the batch routes record from the
thread pool: both are atomic under the GIL, and the sequence comes from
:func:`itertools.count`, whose ``next`` is too).
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field
from typing import Any

import orjson

from grid.estimate import Estimate


@dataclass
class Latest:
    """One feeder's latest estimate.

    Attributes:
        seq: its sequence number (increasing over the process, across feeders).
        estimate: the estimate, as the route answered it.
        received_unix_s: when it was recorded (seconds since the epoch).
    """

    seq: int
    estimate: Estimate
    received_unix_s: float
    _json: bytes | None = field(default=None, repr=False)

    def to_json_bytes(self) -> bytes:
        """``{"seq", "received_unix_s", "estimate": <the answer's own JSON>}``, made once."""
        if self._json is None:
            head = orjson.dumps({"seq": self.seq, "received_unix_s": self.received_unix_s})
            self._json = head[:-1] + b',"estimate":' + self.estimate.to_json_bytes() + b"}"
        return self._json


class LatestEstimates:
    """The newest estimate of each feeder (bounded: one per feeder)."""

    def __init__(self) -> None:
        self._items: dict[str, tuple[int, Estimate, float]] = {}
        self._views: dict[str, Latest] = {}
        self._seq = itertools.count(1)

    def record(self, feeder: str, estimate: Estimate) -> None:
        """Keep ``estimate`` as ``feeder``'s latest (a reference; nothing is copied)."""
        self._items[feeder] = (next(self._seq), estimate, time.time())

    def seq(self, feeder: str) -> int:
        """The sequence number of ``feeder``'s latest estimate; 0 when it has none."""
        item = self._items.get(feeder)
        return item[0] if item is not None else 0

    def get(self, feeder: str) -> Latest | None:
        """``feeder``'s latest estimate, or None before its first."""
        item = self._items.get(feeder)
        if item is None:
            return None
        view = self._views.get(feeder)
        if view is None or view.seq != item[0]:
            view = Latest(seq=item[0], estimate=item[1], received_unix_s=item[2])
            self._views[feeder] = view
        return view

    def __len__(self) -> int:
        return len(self._items)

    def feeders(self) -> list[str]:
        """The feeders that have an estimate."""
        return sorted(self._items)

    def to_json(self, feeder: str) -> dict[str, Any] | None:
        """The latest estimate's document as :meth:`Latest.to_json_bytes` writes it."""
        view = self.get(feeder)
        return orjson.loads(view.to_json_bytes()) if view is not None else None
