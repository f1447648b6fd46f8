"""The estimate route's fast path: a snapshot body read as a known one with new numbers.

A SCADA system posts the same snapshot again and again with only its numbers changed.
Once such a body has been read the ordinary way (orjson, the header check, the
:class:`~service.snapshot.SnapshotParser`) into a measurement block, its text is kept as
a template: the body with ``%s`` in place of each JSON number. A later body is tried
against the templates first. Its runs of number characters are picked out
(``bytes.translate`` and ``split``, in C), and the template filled with the runs at the
numbers' places must give the body back byte for byte, and orjson must read every one of
them as a number. The body is then the known one with other numbers: its measurements
are the known layout with these values, checked as the parser checks a block (finite,
magnitudes not negative, sigmas positive), and its header is the known one (``index``
checked to be an integer). Whatever else comes (a body no template gives back, a number
the checks refuse) is read the ordinary way, which gives every answer and every error.

What it saves: decoding the whole body into Python objects and walking its measurement
dicts. For the 21 kB IEEE 123 scenario-1 snapshot that is some 170 µs (orjson 75, the
parser 95) against some 90 µs here, measured on the bench machine;
``dsse bench --only http`` times both ways (``p2n2_request_ms``).
"""

from __future__ import annotations

import bisect
import re
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from operator import itemgetter
from typing import Any

import numpy as np
import orjson

from grid.measurements import CHANNELS, SIGMA_KEYS, Measurement, MeasurementBlock, MeasurementLayout

_NUMBER_CHARS = b"0123456789.eE+-"
_RUNS = bytes(c if c in _NUMBER_CHARS else 0x20 for c in range(256))  # the rest: spaces
_RUN = re.compile(rb"[0-9.eE+\-]+")
_QUOTE = re.compile(rb'"')
_MAGNITUDE_FIRST = frozenset({"voltage_phasor", "voltage_magnitude", "current_phasor"})


@dataclass(frozen=True, eq=False)
class _Template:
    """A body kept as text with ``%s`` for its numbers, and what each number is.

    Positions index the body's numbers in document order.
    """

    text: bytes  # "%" escaped
    n_runs: int  # runs of number characters in the body (in strings too)
    pick: Callable[[list[bytes]], tuple[bytes, ...]]  # the runs that are its numbers
    value_index: np.ndarray  # the block's values, in layout order
    sigma_index: np.ndarray  # its sigmas
    magnitude_index: np.ndarray  # numbers that must not be negative
    integer_index: np.ndarray  # numbers that must be integers (the header's index)
    layout: MeasurementLayout
    method: str | None  # the method the body names


class SnapshotTemplates:
    """The templates of one feeder's snapshot bodies (see the module docstring).

    Args:
        kept: templates kept (the oldest goes first).
    """

    _LEARN_EVERY_S = 0.1  # a client whose bodies never recur costs one template a 0.1 s

    def __init__(self, kept: int = 8) -> None:
        self.kept = kept
        self._by_runs: dict[int, list[_Template]] = {}
        self._order: list[_Template] = []
        self._last_miss_runs = -1
        self._last_learn_s = -1e9

    def __len__(self) -> int:
        return len(self._order)

    def read(self, raw: bytes) -> tuple[str | None, MeasurementBlock] | None:
        """(the method the body names, its measurements) where a template gives it, else None.

        None as well for a body a template gives but whose numbers the checks refuse:
        the ordinary reading then says what is wrong.
        """
        if not self._order:
            return None
        runs = raw.translate(_RUNS).split()
        for tpl in self._by_runs.get(len(runs), ()):
            picked = tpl.pick(runs)
            if tpl.text % picked != raw:
                continue
            try:
                arr = np.array(orjson.loads(b"[" + b",".join(picked) + b"]"), dtype=float)
            except (orjson.JSONDecodeError, OverflowError, TypeError):
                return None  # not a JSON number, or one beyond a double
            if not (np.isfinite(arr).all() and (arr[tpl.magnitude_index] >= 0).all()):
                return None
            sigmas = arr[tpl.sigma_index]
            ints = arr[tpl.integer_index]
            if not ((sigmas > 0).all() and (ints == np.floor(ints)).all()):
                return None
            return tpl.method, MeasurementBlock(tpl.layout, arr[tpl.value_index], sigmas)
        return None

    def learn(self, raw: bytes, body: Any, method: str | None,
              measurements: Sequence[Measurement]) -> None:
        """Keep ``raw`` as a template, read the ordinary way into ``measurements``.

        Only a body that recurs in shape (the same count of number runs as the last one
        no template gave) and whose measurements are a block is kept; and only where
        every number in it is a measurement's value or sigma, the header's ``index``, or
        in its ``truth``.
        """
        if not isinstance(measurements, MeasurementBlock) or b"\\" in raw:
            return  # an escaped quote would hide where strings end
        runs = raw.translate(_RUNS).split()
        now = time.monotonic()
        recurs, self._last_miss_runs = len(runs) == self._last_miss_runs, len(runs)
        if not recurs or now - self._last_learn_s < self._LEARN_EVERY_S:
            return
        self._last_learn_s = now
        tpl = _build(raw, body, method, measurements, len(runs))
        if tpl is None:
            return
        self._order.append(tpl)
        self._by_runs.setdefault(tpl.n_runs, []).append(tpl)
        if len(self._order) > self.kept:
            old = self._order.pop(0)
            self._by_runs[old.n_runs].remove(old)


def _leaves(node: Any, path: tuple[Any, ...]) -> Iterator[tuple[tuple[Any, ...], Any]]:
    """Every number of a decoded document with its path, in document order."""
    t = type(node)
    if t is dict:
        for k, v in node.items():
            yield from _leaves(v, (*path, k))
    elif t is list:
        for i, v in enumerate(node):
            yield from _leaves(v, (*path, i))
    elif t is int or t is float:
        yield path, node


def _build(raw: bytes, body: Any, method: str | None, block: MeasurementBlock,
           n_runs: int) -> _Template | None:
    """The template of ``raw`` (decoded ``body``, measurements ``block``), or None."""
    spans = [m.span() for m in _RUN.finditer(raw)]
    quotes = [m.start() for m in _QUOTE.finditer(raw)]
    numbers = [k for k, (a, _) in enumerate(spans) if bisect.bisect(quotes, a) % 2 == 0]
    leaves = list(_leaves(body, ()))
    if len(spans) != n_runs or len(numbers) != len(leaves) or not numbers:
        return None  # e.g. a run outside strings that is not a number (true, false)
    lay = block.layout
    value_at = [-1] * lay.n_values
    sigma_at = [-1] * lay.n_sigmas
    magnitudes: list[int] = []
    integers: list[int] = []
    for pos, ((a, b), (path, value)) in enumerate(zip((spans[k] for k in numbers), leaves,
                                                      strict=True)):
        try:
            same = orjson.loads(raw[a:b]) == value
        except orjson.JSONDecodeError:
            same = False
        if not same:
            return None
        if path == ("index",):
            integers.append(pos)
        elif path[0] == "truth":
            pass
        elif len(path) == 3 and path[0] == "measurements":
            i, key = path[1], path[2]
            kind = lay.kinds[i]
            if key in CHANNELS[kind]:
                c = CHANNELS[kind].index(key)
                value_at[lay.value_offsets[i] + c] = pos
                if c == 0 and kind in _MAGNITUDE_FIRST:
                    magnitudes.append(pos)
            elif key in SIGMA_KEYS[kind]:
                sigma_at[lay.sigma_offsets[i] + SIGMA_KEYS[kind].index(key)] = pos
            else:
                return None
        else:
            return None
    if -1 in value_at or -1 in sigma_at:
        return None
    arr = np.array([v for _, v in leaves], dtype=float)
    value_index, sigma_index = (np.asarray(x, dtype=np.intp) for x in (value_at, sigma_at))
    if not (np.array_equal(arr[value_index], block.values)
            and np.array_equal(arr[sigma_index], block.sigmas)):
        return None
    parts: list[bytes] = []
    end = 0
    for k in numbers:
        a, b = spans[k]
        parts.append(raw[end:a].replace(b"%", b"%%"))
        end = b
    parts.append(raw[end:].replace(b"%", b"%%"))
    get = itemgetter(*numbers)
    pick = get if len(numbers) > 1 else (lambda runs: (get(runs),))
    return _Template(text=b"%s".join(parts), n_runs=n_runs, pick=pick,
                     value_index=value_index, sigma_index=sigma_index,
                     magnitude_index=np.asarray(magnitudes, dtype=np.intp),
                     integer_index=np.asarray(integers, dtype=np.intp), layout=lay,
                     method=method)
