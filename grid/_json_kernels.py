"""Compiled writer of an estimate's node list, the JSON text the service answers with.

:meth:`grid.estimate.Estimate.to_json_bytes` writes each node's four numbers rounded to
ten significant digits (:func:`grid.estimate.round_significant`) as orjson writes that
double: its shortest decimal, in fixed notation from 1e-5 up and as ``1.5e-6`` below,
``null`` where it is not finite. The shortest decimal of a double rounded to ten
significant digits is those ten digits without their trailing zeros (distinct decimals
of 15 digits or fewer are distinct doubles), so the digits come from the rounded integer
itself, with no float-to-text conversion. One pass over the feeder's node texts
replaces rounding, orjson's text of the array, its split into one bytes object a number
and a ``%`` format of the node list.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

# 10**k for k = 0..22, exact doubles: the scales round_significant multiplies by
_POW10 = np.array([10.0 ** k for k in range(23)])
# 10**e as doubles for e = -14..10: a magnitude's decimal exponent, checked by comparison.
# Written here: 1e-13 <= |x| < 1e10, round_significant's common case.
_DECADES = np.array([10.0 ** e for e in range(-14, 11)])
_LOWEST_EXP = -14  # of _DECADES

_VA = np.frombuffer(b',"va_deg":', dtype=np.uint8).copy()
_SVM = np.frombuffer(b',"sigma_vm_pu":', dtype=np.uint8).copy()
_SVA = np.frombuffer(b',"sigma_va_deg":', dtype=np.uint8).copy()

_PAIRS = np.frombuffer("".join(f"{k:02d}" for k in range(100)).encode(), dtype=np.uint8).copy()

NUMBER_MAX_BYTES = 24  # "-0.00001234567891" or "-1.234567891e-13" and then some


@intrinsic
def _copy(typingctx: Any, dst: Any, dst_start: Any, src: Any, src_start: Any,
          count: Any) -> Any:
    """``dst[dst_start:dst_start + count] = src[src_start:src_start + count]`` as memcpy.

    Numba's own slice copy of the short texts between numbers goes a byte at a time (14
    of an IEEE 123 answer's 28 µs); this is one call to memcpy each (1.6 µs all told).
    """
    sig = types.void(dst, types.intp, src, types.intp, types.intp)

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> None:
        d, d0, s, s0, n = args
        d_ary = context.make_array(signature.args[0])(context, builder, d)
        s_ary = context.make_array(signature.args[2])(context, builder, s)
        cgutils.raw_memcpy(builder, builder.gep(d_ary.data, [d0]),
                           builder.gep(s_ary.data, [s0]), n, 1)

    return sig, codegen


@njit(cache=True, nogil=True, inline="always")
def _put(out: np.ndarray, pos: int, text: np.ndarray) -> int:
    _copy(out, pos, text, 0, text.shape[0])
    return pos + text.shape[0]


@njit(cache=True, nogil=True, inline="always")
def write_number(x: float, out: np.ndarray, pos: int, digits: np.ndarray) -> int:
    """Write ``x`` as the estimate JSON does at ``out[pos:]``; the position after it.

    -1 where ``|x|`` is outside 1e-13 to 1e10 (and not zero): the caller writes those
    another way. ``digits``: scratch of at least 10 bytes.
    """
    if not np.isfinite(x):
        out[pos] = 110  # null
        out[pos + 1] = 117
        out[pos + 2] = 108
        out[pos + 3] = 108
        return pos + 4
    if x == 0.0:
        if np.signbit(x):
            out[pos] = 45
            pos += 1
        out[pos] = 48
        out[pos + 1] = 46
        out[pos + 2] = 48
        return pos + 3
    a = -x if x < 0.0 else x
    if a < _DECADES[1] or a >= _DECADES[_DECADES.shape[0] - 1]:
        return -1
    e = ((math.frexp(a)[1] - 1) * 1233) >> 12  # floor(log10) of a's power of two
    if a >= _DECADES[e - _LOWEST_EXP + 1]:
        e += 1
    m = np.uint64(np.rint(a * _POW10[9 - e]))  # as round_significant rounds: 1e9..1e10
    if m >= np.uint64(10_000_000_000):
        m = np.uint64(1_000_000_000)
        e += 1
    for k in range(4, -1, -1):  # ten digits, most significant first, two at a time
        r = m % np.uint64(100)
        m //= np.uint64(100)
        digits[2 * k] = _PAIRS[2 * r]
        digits[2 * k + 1] = _PAIRS[2 * r + 1]
    nd = 10
    while digits[nd - 1] == 48:
        nd -= 1
    if x < 0.0:
        out[pos] = 45
        pos += 1
    if e >= 0:  # ddd.ddd, or ddd000.0
        whole = min(nd, e + 1)
        _copy(out, pos, digits, 0, whole)
        pos += whole
        for k in range(e + 1 - whole):
            out[pos + k] = 48
        pos += e + 1 - whole
        out[pos] = 46
        pos += 1
        if nd > whole:
            _copy(out, pos, digits, whole, nd - whole)
            pos += nd - whole
        else:
            out[pos] = 48
            pos += 1
    elif e >= -5:  # 0.000ddd
        out[pos] = 48
        out[pos + 1] = 46
        pos += 2
        for k in range(-e - 1):
            out[pos + k] = 48
        pos += -e - 1
        _copy(out, pos, digits, 0, nd)
        pos += nd
    else:  # d.ddde-N
        out[pos] = digits[0]
        pos += 1
        if nd > 1:
            out[pos] = 46
            pos += 1
            for k in range(1, nd):
                out[pos + k - 1] = digits[k]
            pos += nd - 1
        out[pos] = 101
        out[pos + 1] = 45
        pos += 2
        if e <= -10:
            out[pos] = 48 + (-e) // 10
            pos += 1
        out[pos] = 48 + (-e) % 10
        pos += 1
    return pos


@njit(cache=True, nogil=True)
def write_sigma_tails(svm: np.ndarray, sva: np.ndarray, out: np.ndarray,
                      tail_end: np.ndarray) -> int:
    """Each node's text after its angle, with its sigmas, into ``out``; the length or -1.

    Node ``i``'s is ``,"sigma_vm_pu":<svm[i]>,"sigma_va_deg":<sva[i]>}``, ending at
    ``tail_end[i]``. -1 where a number needs the other way (see :func:`write_number`).
    ``out`` must hold ``n * (2 * NUMBER_MAX_BYTES + 32)`` bytes.
    """
    digits = np.empty(10, dtype=np.uint8)
    pos = 0
    for i in range(svm.shape[0]):
        pos = _put(out, pos, _SVM)
        pos = write_number(svm[i], out, pos, digits)
        if pos < 0:
            return -1
        pos = _put(out, pos, _SVA)
        pos = write_number(sva[i], out, pos, digits)
        if pos < 0:
            return -1
        out[pos] = 125
        pos += 1
        tail_end[i] = pos
    return pos


@njit(cache=True, nogil=True)
def write_node_list(heads: np.ndarray, head_end: np.ndarray, vm: np.ndarray,
                    va: np.ndarray, tails: np.ndarray, tail_end: np.ndarray) -> np.ndarray:
    """The node list's bytes; empty where a number needs the other way.

    Node ``i``'s text is ``heads[head_end[i - 1]:head_end[i]]`` (up to and with
    ``"vm_pu":``), its magnitude, ``,"va_deg":``, its angle, then
    ``tails[tail_end[i - 1]:tail_end[i]]`` (its sigmas and the closing brace).
    """
    n = vm.shape[0]
    out = np.empty(heads.shape[0] + tails.shape[0] + n * (2 * NUMBER_MAX_BYTES + 16),
                   dtype=np.uint8)
    digits = np.empty(10, dtype=np.uint8)
    pos = 0
    h0 = 0
    t0 = 0
    for i in range(n):
        h1 = head_end[i]
        _copy(out, pos, heads, h0, h1 - h0)
        pos += h1 - h0
        h0 = h1
        pos = write_number(vm[i], out, pos, digits)
        if pos < 0:
            return out[:0]
        pos = _put(out, pos, _VA)
        pos = write_number(va[i], out, pos, digits)
        if pos < 0:
            return out[:0]
        t1 = tail_end[i]
        _copy(out, pos, tails, t0, t1 - t0)
        pos += t1 - t0
        t0 = t1
    return out[:pos]
