"""Compiled kernels of the WLS estimators.

The structured gain's (:class:`grid.wls._StructuredGain`), and the sparse formulation's
rows and equilibration (:class:`grid.wls.SparseWlsEstimator`).

Each kernel replaces a few dozen small NumPy operations on arrays of a few hundred
entries, whose call overhead, not their arithmetic, was most of a snapshot's time.
Compiled by Numba on first use and cached beside this file. They touch no Python object
and run without the GIL (``nogil``): estimates on several threads of one process (the
service's estimation pool without worker processes) overlap there.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def nonlinear_terms(u: np.ndarray, vol: np.ndarray, el_cols: np.ndarray, pw_el: np.ndarray,
                    pw_row: np.ndarray, pq_target: np.ndarray, sc: np.ndarray,
                    split_a: np.ndarray, split_b: np.ndarray, split_k: np.ndarray,
                    sw: np.ndarray, tv_vm: np.ndarray, vm_target: np.ndarray,
                    vm_sc: np.ndarray, r: np.ndarray, alpha: np.ndarray, beta: np.ndarray,
                    gamma: np.ndarray, agg: np.ndarray,
                    aggb: np.ndarray, wv: np.ndarray) -> None:
    """Residuals, entries and gradient of the nonlinear rows at ``u``.

    Fills ``r`` (whitened residuals: power rows P, Q per measurement, magnitude rows,
    phase-split rows P, Q per pair), ``alpha`` and ``beta`` (each entry's derivative
    ``Re(alpha dU_e + beta dI_e)``, in the estimator's entry order), ``gamma`` (the
    magnitude rows' ``conj(V)/|V|`` times their scale), the magnitude rows' part of
    ``wv`` (the gradient's complex form ``sum_rows r w_row``, whose float view of the
    conjugate is the real gradient) and ``agg``, ``aggb``, the element sums that make the
    rest of it: ``wv += agg dtv``, ``wv[el_cols] += aggb``. ``vol``: element voltages.
    """
    ne = vol.shape[0]
    nu = u.shape[0]
    npw = pq_target.shape[0]
    m = pw_el.shape[0]
    nv = vm_target.shape[0]
    k2 = split_a.shape[0]
    cur = np.empty(ne, dtype=np.complex128)
    for e in range(ne):
        cur[e] = u[el_cols[e]]
    s_m = np.zeros(npw, dtype=np.complex128)
    for i in range(m):
        e = pw_el[i]
        s_m[pw_row[i]] += vol[e] * np.conj(cur[e])
    for i in range(npw):
        r[2 * i] = (pq_target[i, 0] - s_m[i].real) * sc[i, 0]
        r[2 * i + 1] = (pq_target[i, 1] - s_m[i].imag) * sc[i, 1]
    agg[:] = 0.0
    aggb[:] = 0.0
    for i in range(m):
        e = pw_el[i]
        row = pw_row[i]
        s_p = sc[row, 0]
        s_q = sc[row, 1]
        ci = np.conj(cur[e])
        cu = np.conj(vol[e])
        alpha[i] = s_p * ci
        alpha[m + i] = -1j * s_q * ci
        beta[i] = s_p * cu
        beta[m + i] = 1j * s_q * cu
        rp = r[2 * row]
        rq = r[2 * row + 1]
        agg[e] += alpha[i] * rp + alpha[m + i] * rq
        aggb[e] += beta[i] * rp + beta[m + i] * rq
    base = 2 * npw
    for v in range(nv):
        vn = 0j
        for j in range(nu):
            vn += tv_vm[v, j] * u[j]
        va = max(abs(vn), 1e-12)
        r[base + v] = (vm_target[v] - va) * vm_sc[v]
        gamma[v] = np.conj(vn) / va * vm_sc[v]
        g = gamma[v] * r[base + v]
        for j in range(nu):
            wv[j] += g * tv_vm[v, j]
    base2 = base + nv
    off = 2 * m
    for p in range(k2):
        a = split_a[p]
        b = split_b[p]
        ua = vol[a]
        ub = vol[b]
        aa = max(abs(ua), 1e-12)
        ab = max(abs(ub), 1e-12)
        sa = ua * np.conj(cur[a])
        sb = ub * np.conj(cur[b])
        for j in range(2):
            k = split_k[p, j]
            ga = aa ** k
            gb = ab ** k
            dga = k * aa ** (k - 1.0)
            dgb = k * ab ** (k - 1.0)
            if j == 0:
                pa, pb, rot = sa.real, sb.real, 1.0 + 0j
            else:
                pa, pb, rot = sa.imag, sb.imag, -1j
            s = sw[p, j]
            row = base2 + 2 * p + j
            r[row] = -(pa * gb - pb * ga) * s
            al_a = s * (gb * rot * np.conj(cur[a]) - pb * dga * np.conj(ua) / aa)
            al_b = s * (pa * dgb * np.conj(ub) / ab - ga * rot * np.conj(cur[b]))
            be_a = s * gb * np.conj(rot) * np.conj(ua)
            be_b = -s * ga * np.conj(rot) * np.conj(ub)
            idx = 2 * p + j
            alpha[off + idx] = al_a
            alpha[off + 2 * k2 + idx] = al_b
            beta[off + idx] = be_a
            beta[off + 2 * k2 + idx] = be_b
            agg[a] += al_a * r[row]
            agg[b] += al_b * r[row]
            aggb[a] += be_a * r[row]
            aggb[b] += be_b * r[row]


@njit(cache=True, nogil=True)
def gain_rows(alpha: np.ndarray, beta: np.ndarray, ent_keep: np.ndarray, ent_pos: np.ndarray,
              own_col: np.ndarray,
              ent_on_b: np.ndarray, ent_a_col: np.ndarray, ent_el: np.ndarray,
              dtv: np.ndarray, a_cplx: np.ndarray, hb0: np.ndarray, hb1: np.ndarray,
              ha: np.ndarray) -> None:
    """The block rows of the structured gain from the entries.

    ``hb0, hb1``: each block row's coefficients on its own load's current (Re, Im);
    ``ha`` (block rows x 2 a columns, real form): its exact dependence on the ``a``
    coordinates, through the element voltage (``alpha dtv``) and, for a load in ``a``,
    its own current (``beta``).
    """
    na = a_cplx.shape[0]
    for i in range(ent_keep.shape[0]):
        k = ent_keep[i]
        p = ent_pos[i]
        e = ent_el[i]
        al = alpha[k]
        be = beta[k]
        if ent_on_b[i]:
            # its own current directly and through its own element voltage
            own = be + al * dtv[e, own_col[i]]
            hb0[p] = own.real
            hb1[p] = -own.imag
        else:
            c = ent_a_col[i]
            ha[p, 2 * c] += be.real
            ha[p, 2 * c + 1] -= be.imag
        for j in range(na):
            v = al * dtv[e, a_cplx[j]]
            ha[p, 2 * j] += v.real
            ha[p, 2 * j + 1] -= v.imag


@njit(cache=True, nogil=True)
def dense_entry_rows(alpha: np.ndarray, beta: np.ndarray, first: int, base: int,
                     ent_row: np.ndarray, ent_el: np.ndarray, dtv: np.ndarray,
                     el_cols: np.ndarray, out: np.ndarray) -> None:
    """Real Jacobian rows (``out``, zeroed) of the entries from ``first`` on.

    Row ``ent_row - base`` gets ``alpha dtv_e`` and, at the element's current, ``beta``.
    """
    nu = dtv.shape[1]
    for i in range(first, ent_row.shape[0]):
        row = ent_row[i] - base
        e = ent_el[i]
        al = alpha[i]
        for j in range(nu):
            v = al * dtv[e, j]
            out[row, 2 * j] += v.real
            out[row, 2 * j + 1] -= v.imag
        c = el_cols[e]
        out[row, 2 * c] += beta[i].real
        out[row, 2 * c + 1] -= beta[i].imag


@njit(cache=True, nogil=True)
def block_inverse(h0: np.ndarray, h1: np.ndarray, blk: np.ndarray, n: int, inv: np.ndarray
                 ) -> float:
    """``B^-1`` of the 2 x 2 load blocks (``inv`` columns i00, i01, i11).

    Returns the smallest scaled pivot, or -1 where a block is not positive definite.
    """
    b00 = np.zeros(n)
    b01 = np.zeros(n)
    b11 = np.zeros(n)
    for i in range(h0.shape[0]):
        b = blk[i]
        b00[b] += h0[i] * h0[i]
        b01[b] += h0[i] * h1[i]
        b11[b] += h1[i] * h1[i]
    piv = 1.0
    for b in range(n):
        det = b00[b] * b11[b] - b01[b] * b01[b]
        if not (b00[b] > 0.0) or not (det > 0.0):
            return -1.0
        piv = min(piv, det / (b00[b] * b11[b]))
        inv[b, 0] = b11[b] / det
        inv[b, 1] = -b01[b] / det
        inv[b, 2] = b00[b] / det
    return piv


@njit(cache=True, nogil=True)
def apply_binv(a: np.ndarray, inv: np.ndarray, out: np.ndarray) -> None:
    """``out = A B^-1`` over the b coordinates (every Re part, then every Im)."""
    n = inv.shape[0]
    for r in range(a.shape[0]):
        for b in range(n):
            x0 = a[r, b]
            x1 = a[r, n + b]
            out[r, b] = x0 * inv[b, 0] + x1 * inv[b, 1]
            out[r, n + b] = x0 * inv[b, 1] + x1 * inv[b, 2]


@njit(cache=True, nogil=True)
def add_block_coupling(ha: np.ndarray, on_rows: np.ndarray, blk: np.ndarray, h0: np.ndarray,
                       h1: np.ndarray, n: int, g_ab: np.ndarray) -> None:
    """``g_ab += ha^T Hb`` with ``Hb`` the block rows' b part (two entries a row)."""
    na = ha.shape[1]
    for i in range(on_rows.shape[0]):
        p = on_rows[i]
        b = blk[i]
        for j in range(na):
            g_ab[j, b] += ha[p, j] * h0[i]
            g_ab[j, n + b] += ha[p, j] * h1[i]


@njit(cache=True, nogil=True)
def _forward(ls: np.ndarray, v: np.ndarray, y: np.ndarray) -> None:
    """``y = L^-1 v`` for lower-triangular ``L``."""
    n = ls.shape[0]
    for i in range(n):
        acc = v[i]
        for j in range(i):
            acc -= ls[i, j] * y[j]
        y[i] = acc / ls[i, i]


@njit(cache=True, nogil=True)
def _backward(ls: np.ndarray, z: np.ndarray, x: np.ndarray) -> None:
    """``x = L^-T z`` for lower-triangular ``L``."""
    n = ls.shape[0]
    for i in range(n - 1, -1, -1):
        acc = z[i]
        for j in range(i + 1, n):
            acc -= ls[j, i] * x[j]
        x[i] = acc / ls[i, i]


@njit(cache=True, nogil=True)
def node_covariance(r: np.ndarray, k: int, tv_a: np.ndarray, ls: np.ndarray,
                    sq_inv: np.ndarray, crr: np.ndarray, cii: np.ndarray,
                    cri: np.ndarray) -> None:
    """``Cov(Re V), Cov(Im V), Cov(Re V, Im V)`` of every node (see ``node_covariance``).

    ``r``: the node rows (every Re row, then every Im) times ``[K^T, X]``; the first
    ``k`` columns are the Woodbury part, the rest the Schur part against ``tv_a``.
    ``sq_inv``: the layout's ``a^2, b^2, ab`` rows times the blocks' ``(i00, i11, i01)``.
    """
    nn = crr.shape[0]
    na = ls.shape[0]
    # the Schur part of every node row at once: L^-1 (R_a - T_a)^T, a row op at a time
    v = np.empty((na, 2 * nn))
    for p in range(2 * nn):
        for j in range(na):
            v[j, p] = r[p, k + j] - tv_a[p, j]
    y = _lower_solve(ls, v)
    for i in range(nn):
        a2_0, a2_1, a2_2 = sq_inv[i, 0], sq_inv[i, 1], sq_inv[i, 2]
        b2_0, b2_1, b2_2 = sq_inv[nn + i, 0], sq_inv[nn + i, 1], sq_inv[nn + i, 2]
        ab_0, ab_1, ab_2 = sq_inv[2 * nn + i, 0], sq_inv[2 * nn + i, 1], sq_inv[2 * nn + i, 2]
        c_rr = a2_0 + 2.0 * ab_2 + b2_1
        c_ii = b2_0 - 2.0 * ab_2 + a2_1
        c_ri = -ab_0 + (a2_2 - b2_2) + ab_1
        for c in range(k):
            pr = r[i, c]
            pi = r[nn + i, c]
            c_rr -= pr * pr
            c_ii -= pi * pi
            c_ri -= pr * pi
        for j in range(na):
            yr = y[j, i]
            yi = y[j, nn + i]
            c_rr += yr * yr
            c_ii += yi * yi
            c_ri += yr * yi
        crr[i] = c_rr
        cii[i] = c_ii
        cri[i] = c_ri


@njit(cache=True, nogil=True)
def _row_update(yr: np.ndarray, yi: np.ndarray, i: int, j: int, fr: float, fi: float) -> None:
    """Row ``i`` of ``y = yr + j yi`` less ``(fr + j fi)`` times row ``j``."""
    for c in range(yr.shape[1]):
        a = yr[j, c]
        b = yi[j, c]
        yr[i, c] -= fr * a - fi * b
        yi[i, c] -= fr * b + fi * a


@njit(cache=True, nogil=True)
def _row_scale(yr: np.ndarray, yi: np.ndarray, i: int, dr: float, di: float) -> None:
    """Row ``i`` of ``y = yr + j yi`` divided by ``dr + j di``."""
    den = dr * dr + di * di
    qr = dr / den
    qi = -di / den
    for c in range(yr.shape[1]):
        a = yr[i, c]
        b = yi[i, c]
        yr[i, c] = a * qr - b * qi
        yi[i, c] = a * qi + b * qr


@njit(cache=True, nogil=True)
def sparse_node_rows(l_ptr: np.ndarray, l_idx: np.ndarray, l_re: np.ndarray,
                     l_im: np.ndarray, u_ptr: np.ndarray, u_idx: np.ndarray,
                     u_re: np.ndarray, u_im: np.ndarray, perm_r: np.ndarray,
                     perm_c: np.ndarray, other: np.ndarray, b_ptr: np.ndarray,
                     b_pos: np.ndarray, b_val: np.ndarray, w: np.ndarray,
                     nn: int) -> np.ndarray:
    """The node rows over the b coordinates times ``w``, through the sparse LU of ``Y_oo``.

    What ``tv_b @ w`` gives (every node's Re row, then every Im row) without the dense
    node-by-load matrix: the b blocks' currents ``w`` (every Re part, then every Im, by
    columns) enter at their nodes (``b_ptr``, ``b_pos``: positions among the non-source
    nodes, ``b_val``: incidence), and ``Y_oo V = i`` is solved for every column at once
    with the factors ``Pr Y_oo Pc = L U`` (rows of L and U as CSR, real and imaginary
    parts apart). The source nodes' rows are zero. Cost: the factors' nonzeros times the
    columns, where the dense product costs the nodes times the loads times the columns.
    """
    n = perm_r.shape[0]
    nblk = b_ptr.shape[0] - 1
    m = w.shape[1]
    yr = np.zeros((n, m))
    yi = np.zeros((n, m))
    for j in range(nblk):
        for q in range(b_ptr[j], b_ptr[j + 1]):
            p = perm_r[b_pos[q]]
            c = b_val[q]
            for k in range(m):
                yr[p, k] += c * w[j, k]
                yi[p, k] += c * w[nblk + j, k]
    for i in range(n):  # L y = Pr i
        dr, di = 1.0, 0.0
        for q in range(l_ptr[i], l_ptr[i + 1]):
            j = l_idx[q]
            if j < i:
                _row_update(yr, yi, i, j, l_re[q], l_im[q])
            elif j == i:
                dr, di = l_re[q], l_im[q]
        if dr != 1.0 or di != 0.0:
            _row_scale(yr, yi, i, dr, di)
    for i in range(n - 1, -1, -1):  # U z = y
        dr, di = 1.0, 0.0
        for q in range(u_ptr[i], u_ptr[i + 1]):
            j = u_idx[q]
            if j > i:
                _row_update(yr, yi, i, j, u_re[q], u_im[q])
            elif j == i:
                dr, di = u_re[q], u_im[q]
        _row_scale(yr, yi, i, dr, di)
    out = np.zeros((2 * nn, m))
    for i in range(n):  # V_o = Pc z
        src = perm_c[i]
        node = other[i]
        for k in range(m):
            out[node, k] = yr[src, k]
            out[nn + node, k] = yi[src, k]
    return out


@njit(cache=True, nogil=True)
def block_row_variance(h0: np.ndarray, h1: np.ndarray, blk: np.ndarray, on_rows: np.ndarray,
                       inv: np.ndarray, kt: np.ndarray, hbx_minus_ha: np.ndarray,
                       ls: np.ndarray, out: np.ndarray) -> None:
    """``diag(H G^-1 H^T)`` of the block rows (``out``, zeroed).

    ``hbx_minus_ha``: each block row's ``h_b X - h_a`` (block rows x a).
    """
    n = inv.shape[0]
    k = kt.shape[0]
    na = ls.shape[0]
    for i in range(on_rows.shape[0]):
        b = blk[i]
        x0 = h0[i]
        x1 = h1[i]
        t = x0 * x0 * inv[b, 0] + 2.0 * x0 * x1 * inv[b, 1] + x1 * x1 * inv[b, 2]
        for c in range(k):
            v = kt[c, b] * x0 + kt[c, n + b] * x1
            t -= v * v
        out[on_rows[i]] = t
    y = _lower_solve(ls, np.ascontiguousarray(hbx_minus_ha.T))  # every row at once
    for j in range(na):
        for p in range(out.shape[0]):
            out[p] += y[j, p] * y[j, p]



@njit(cache=True, nogil=True)
def structured_solve(rhs: np.ndarray, b_idx: np.ndarray, a_idx: np.ndarray, inv: np.ndarray,
                     kb: np.ndarray, lm: np.ndarray, g_ab: np.ndarray, x: np.ndarray,
                     ls: np.ndarray, out: np.ndarray) -> None:
    """``out = G^-1 rhs`` with the structured gain's pieces (see ``_StructuredGain``)."""
    n = inv.shape[0]
    nb = b_idx.shape[0]
    na = a_idx.shape[0]
    g = np.empty(nb)
    y = np.empty(nb)
    for i in range(nb):
        g[i] = rhs[b_idx[i]]
    for b in range(n):
        y[b] = g[b] * inv[b, 0] + g[n + b] * inv[b, 1]
        y[n + b] = g[b] * inv[b, 1] + g[n + b] * inv[b, 2]
    # the products through BLAS: as loops, their sums ran at an addition's latency
    t = np.dot(kb, g)
    tm = np.empty_like(t)
    _forward(lm, t, tm)
    _backward(lm, tm, t)  # t = M^-1 kb g
    y -= np.dot(t, kb)
    gy = np.dot(g_ab, y)
    v = np.empty(na)
    for j in range(na):
        v[j] = rhs[a_idx[j]] - gy[j]
    z = np.empty(na)
    _forward(ls, v, z)
    xa = np.empty(na)
    _backward(ls, z, xa)
    xx = np.dot(x, xa)
    for i in range(nb):
        out[b_idx[i]] = y[i] - xx[i]
    for j in range(na):
        out[a_idx[j]] = xa[j]



@njit(cache=True, nogil=True)
def _lower_solve(lm: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``L^-1 B`` for lower-triangular ``L`` (k x k) and ``B`` (k x m)."""
    k, m = b.shape
    out = b.copy()
    for i in range(k):
        for c in range(i):
            f = lm[i, c]
            for j in range(m):
                out[i, j] -= f * out[c, j]
        f = 1.0 / lm[i, i]
        for j in range(m):
            out[i, j] *= f
    return out


@njit(cache=True, nogil=True)
def _lower_t_solve(lm: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``L^-T Y`` for lower-triangular ``L`` (k x k) and ``Y`` (k x m), a row at a time."""
    k, m = y.shape
    out = np.empty_like(y)
    acc = np.empty(m)
    for i in range(k - 1, -1, -1):
        for j in range(m):
            acc[j] = y[i, j]
        for c in range(i + 1, k):
            f = lm[c, i]
            for j in range(m):
                acc[j] -= f * out[c, j]
        f = 1.0 / lm[i, i]
        for j in range(m):
            out[i, j] = acc[j] * f
    return out


@njit(cache=True, nogil=True)
def _cho_solve(lm: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``M^-1 B`` for ``M = L L^T`` (``lm``: L, k x k) and ``B`` (k x m), by rows.

    Row operations over the m columns at once: the column-by-column back substitution,
    a copy and a dot product a column, took three times as long (29 against 10 us at
    k = 44, m = 18).
    """
    return _lower_t_solve(lm, _lower_solve(lm, b))


@njit(cache=True, nogil=True)
def structured_factor(d: np.ndarray, rows_b: np.ndarray, rows_a: np.ndarray,
                      b_idx: np.ndarray, a_idx: np.ndarray, h0: np.ndarray, h1: np.ndarray,
                      blk: np.ndarray, n: int, ha: np.ndarray, on_rows: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                 np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """The pieces of ``_StructuredGain`` (see its docstring), in one call.

    ``rows_b``: the dense rows ``D`` with entries over the b coordinates; ``rows_a``: those
    over the a coordinates alone (a PMU at the source), which add to ``G_aa`` only and
    stay out of the Woodbury part (``D_b``, ``M``, ``K``), each of whose rows costs.

    Returns ``(inv, d_b, d_a, d0_a, lm, kb, g_ab, x, ls, min_pivot)`` (``d0_a``: the
    ``rows_a`` over a; ``kb = D_b B^-1``, so that ``K = L_M^-1 kb``, which only the
    statistics need and make); ``min_pivot`` is -1 where a load block is not positive
    definite (the other pieces are then empty).

    Raises:
        numpy.linalg.LinAlgError: ``M`` or the Schur complement is not positive definite.
    """
    k = rows_b.shape[0]
    k0 = rows_a.shape[0]
    nb = b_idx.shape[0]
    na = a_idx.shape[0]
    inv = np.empty((n, 3))
    min_pivot = block_inverse(h0, h1, blk, n, inv)
    empty = np.empty((0, 0))
    if min_pivot < 0.0:
        return inv, empty, empty, empty, empty, empty, empty, empty, empty, -1.0
    d_b = np.empty((k, nb))
    d_a = np.empty((k, na))
    for i in range(k):
        row = rows_b[i]
        for j in range(nb):
            d_b[i, j] = d[row, b_idx[j]]
        for j in range(na):
            d_a[i, j] = d[row, a_idx[j]]
    d0_a = np.empty((k0, na))
    for i in range(k0):
        for j in range(na):
            d0_a[i, j] = d[rows_a[i], a_idx[j]]
    kb = np.empty((k, nb))
    apply_binv(d_b, inv, kb)
    m = kb @ d_b.T
    for i in range(k):
        m[i, i] += 1.0
    lm = np.linalg.cholesky(m)
    g_ab = d_a.T @ d_b
    add_block_coupling(ha, on_rows, blk, h0, h1, n, g_ab)
    g_aa = d_a.T @ d_a + ha.T @ ha + d0_a.T @ d0_a
    gb = np.empty((na, nb))
    apply_binv(g_ab, inv, gb)
    x = np.ascontiguousarray(gb.T) - kb.T @ _cho_solve(lm, kb @ g_ab.T)  # G_bb^-1 G_ba
    s = g_aa - g_ab @ x
    ls = np.linalg.cholesky((s + s.T) / 2.0)
    for j in range(na):
        piv = ls[j, j] * ls[j, j] / max(g_aa[j, j], 1e-300)
        min_pivot = min(min_pivot, piv)
    return inv, d_b, d_a, d0_a, lm, kb, g_ab, x, ls, min_pivot


@njit(cache=True, nogil=True)
def dense_row_variance(lm: np.ndarray, ls: np.ndarray, d_b: np.ndarray, d_a: np.ndarray,
                       d0_a: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``diag(D G^-1 D^T)`` of the dense rows: those over b, then those over a alone.

    The Woodbury part of the rows over b is ``diag(I - M^-1)`` (``D_b B^-1 D_b^T =
    M - I``); the Schur part of every row is its ``D_b X - D_a`` through ``L_S^-1``.
    """
    k = lm.shape[0]
    k0 = d0_a.shape[0]
    # diag(M^-1) = the squared column norms of L_M^-1
    linv = _lower_solve(lm, np.eye(k))
    out = np.ones(k + k0)
    for i in range(k):
        for j in range(k):
            out[j] -= linv[i, j] * linv[i, j]
    for j in range(k0):
        out[k + j] = 0.0
    rows = np.empty((k + k0, ls.shape[0]))
    rows[:k] = d_b @ x - d_a
    rows[k:] = -d0_a
    q = _lower_solve(ls, np.ascontiguousarray(rows.T))
    for i in range(q.shape[0]):
        for j in range(k + k0):
            out[j] += q[i, j] * q[i, j]
    return out


CHORD_CONVERGED = 0
CHORD_REGAIN = 1  # an update above ``keep_pu``: a new gain at the new point
CHORD_DIVERGED = 2
CHORD_NOT_FINITE = 3
CHORD_EXHAUSTED = 4  # ``last`` reached


@njit(cache=True, nogil=True)
def _least_squares(at: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``argmin |A g - b|`` over the few columns of ``A`` (``at``: its columns as rows).

    Gram-Schmidt, orthogonalized twice, and back substitution; a column within rounding
    of the span of those before it gets 0. What ``np.linalg.lstsq`` gives for
    well-conditioned columns, in loops that compile in a second (its LAPACK driver took
    some five at the first start). Rows, so that every product runs along memory.
    """
    m, n = at.shape
    q = at.copy()
    r = np.zeros((m, m))
    keep = np.ones(m, dtype=np.bool_)
    largest = 0.0
    for c in range(m):
        largest = max(largest, np.sqrt(np.dot(at[c], at[c])))
    tol = np.finfo(np.float64).eps * max(n, m) * largest
    for c in range(m):
        for _ in range(2):  # twice is enough (Kahan, Parlett)
            for i in range(c):
                if keep[i]:
                    d = np.dot(q[i], q[c])
                    r[i, c] += d
                    for j in range(n):
                        q[c, j] -= d * q[i, j]
        nrm = np.sqrt(np.dot(q[c], q[c]))
        if nrm <= tol:
            keep[c] = False
            continue
        r[c, c] = nrm
        for j in range(n):
            q[c, j] /= nrm
    g = np.zeros(m)
    for c in range(m - 1, -1, -1):
        if keep[c]:
            acc = np.dot(q[c], b)
            for k in range(c + 1, m):
                acc -= r[c, k] * g[k]
            g[c] = acc / r[c, c]
    return g


@njit(cache=True, nogil=True)
def _anderson_mix(x: np.ndarray, dx: np.ndarray, xh: np.ndarray, fh: np.ndarray,
                  count: int) -> int:
    """Anderson mixing of the kept-gain iteration, in place on ``x``; the new count.

    With a kept gain the iteration ``x -> x + dx(x)`` converges linearly at the rate of
    what the gain leaves out; mixing the last updates (as GMRES would the linear
    iteration's) speeds it up, to the same fixed point (``dx = 0``, the WLS estimate).
    ``xh``, ``fh``: the last iterates and their updates (rows, ``count`` of them, at most
    ``xh.shape[0]``); the least-squares combination of the updates' differences
    (:func:`_least_squares`) corrects ``x + dx``.
    """
    cap = xh.shape[0]
    if count == cap:
        for i in range(cap - 1):
            xh[i] = xh[i + 1]
            fh[i] = fh[i + 1]
        count -= 1
    xh[count] = x
    fh[count] = dx
    count += 1
    n = x.shape[0]
    if count == 1:
        for j in range(n):
            x[j] += dx[j]
        return count
    m = count - 1
    dft = np.empty((m, n))  # the updates' differences, as rows
    for c in range(m):
        for j in range(n):
            dft[c, j] = fh[c + 1, j] - fh[c, j]
    gamma = _least_squares(dft, dx)
    for j in range(n):
        x[j] += dx[j]
    for c in range(m):
        gc = gamma[c]
        for j in range(n):
            x[j] -= (xh[c + 1, j] - xh[c, j] + dft[c, j]) * gc
    return count


@njit(cache=True, nogil=True)
def chord_iterations(x: np.ndarray, first: int, last: int, keep_pu: float, tol_pu: float,
                     diverged_pu: float, memory: int, dtv: np.ndarray, el_cols: np.ndarray,
                     pw_el: np.ndarray, pw_row: np.ndarray, pq_target: np.ndarray,
                     sc: np.ndarray, split_a: np.ndarray, split_b: np.ndarray,
                     split_k: np.ndarray, sw: np.ndarray, tv_vm: np.ndarray,
                     vm_target: np.ndarray, vm_sc: np.ndarray, h_lin: np.ndarray,
                     z_lin: np.ndarray, b_idx: np.ndarray, a_idx: np.ndarray,
                     inv: np.ndarray, kb: np.ndarray, lm: np.ndarray, g_ab: np.ndarray,
                     xs: np.ndarray,
                     ls: np.ndarray, tv: np.ndarray, r_nl: np.ndarray, r_lin: np.ndarray,
                     dx: np.ndarray, agg: np.ndarray, aggb: np.ndarray, wv: np.ndarray,
                     fresh: bool) -> tuple[int, float, int]:
    """Gauss-Newton iterations ``first..last`` on one structured gain, in place on ``x``.

    Each iteration: the residuals and the exact gradient at ``x`` (the nonlinear rows as
    :func:`nonlinear_terms`, the phasor rows ``h_lin``), the update through the gain's
    pieces (:func:`structured_solve`), its largest node-voltage change (``tv``), then
    ``x + dx`` (converged) or Anderson's mix of the updates since the gain was made.
    Stops at convergence, at an update above ``keep_pu`` (the caller makes a new gain
    at the new ``x``), divergence, a non-finite update, or after ``last``. ``r_nl``,
    ``r_lin`` and ``dx`` are the last iteration's residuals (at ``x`` before its
    update) and update. ``fresh``: ``r_nl``, ``agg``, ``aggb`` and ``wv`` already hold
    :func:`nonlinear_terms` at ``x`` (:func:`structured_gain` made them at its point),
    so the first iteration does not make them again.

    Returns:
        ``(iteration, step, status)``, status one of the ``CHORD_*`` codes.
    """
    nu = dtv.shape[1]
    ne = dtv.shape[0]
    n = x.shape[0]
    n_ent = 2 * pw_el.shape[0] + 4 * split_a.shape[0]
    alpha = np.empty(n_ent, dtype=np.complex128)
    beta = np.empty(n_ent, dtype=np.complex128)
    gamma = np.empty(vm_target.shape[0], dtype=np.complex128)
    u = np.empty(nu, dtype=np.complex128)
    vol = np.empty(ne, dtype=np.complex128)
    g = np.empty(n)
    xh = np.empty((memory + 1, n))
    fh = np.empty((memory + 1, n))
    count = 0
    step = np.inf
    dxc = np.empty(nu, dtype=np.complex128)
    for it in range(first, last + 1):
        if not (fresh and it == first):
            for j in range(nu):
                u[j] = x[2 * j] + 1j * x[2 * j + 1]
            vol[:] = np.dot(dtv, u)  # the products through BLAS, as NumPy's
            wv[:] = 0.0
            nonlinear_terms(u, vol, el_cols, pw_el, pw_row, pq_target, sc, split_a, split_b,
                            split_k, sw, tv_vm, vm_target, vm_sc, r_nl, alpha, beta, gamma,
                            agg, aggb, wv)
        wv += np.dot(agg, dtv)
        for e in range(ne):
            wv[el_cols[e]] += aggb[e]
        for j in range(nu):
            g[2 * j] = wv[j].real
            g[2 * j + 1] = -wv[j].imag
        r_lin[:] = z_lin - np.dot(h_lin, x)
        g += np.dot(r_lin, h_lin)
        structured_solve(g, b_idx, a_idx, inv, kb, lm, g_ab, xs, ls, dx)
        if not np.isfinite(dx).all():
            return it, step, CHORD_NOT_FINITE
        for j in range(nu):
            dxc[j] = dx[2 * j] + 1j * dx[2 * j + 1]
        step = np.abs(np.dot(tv, dxc)).max()
        if step < tol_pu:
            for j in range(n):
                x[j] += dx[j]
            return it, step, CHORD_CONVERGED
        count = _anderson_mix(x, dx, xh, fh, count)
        if step > diverged_pu:
            return it, step, CHORD_DIVERGED
        if step > keep_pu:
            return it, step, CHORD_REGAIN
    return last, step, CHORD_EXHAUSTED


@njit(cache=True, nogil=True)
def structured_statistics(v: np.ndarray, y_rows: tuple, b_inc: tuple, kb: np.ndarray,
                          xs: np.ndarray, inv: np.ndarray, tv_sq: np.ndarray,
                          tv_a: np.ndarray, ls: np.ndarray, lm: np.ndarray,
                          d_b: np.ndarray, d_a: np.ndarray, d0_a: np.ndarray,
                          h0: np.ndarray, h1: np.ndarray,
                          blk: np.ndarray, on_rows: np.ndarray, ha: np.ndarray,
                          dense_pos: np.ndarray, blk_pos: np.ndarray, r: np.ndarray,
                          weight: np.ndarray, row_meas: np.ndarray, omega_min: float
                          ) -> tuple[np.ndarray, np.ndarray, float, int]:
    """The structured gain's statistics in one call: node sigmas and the largest residual.

    ``v``: the estimated node voltages; ``y_rows``, ``b_inc``: as
    :func:`sparse_node_rows` takes them; ``kb``, ``xs``, ``inv``, ``ls``, ``lm``, ``d_b``,
    ``d_a``, ``d0_a``: the gain's pieces (:func:`structured_factor`); ``tv_sq``: the node rows'
    ``a^2, b^2, ab`` over the b blocks (single precision); ``h0``, ``h1``, ``blk``,
    ``on_rows``, ``ha``: the block rows. ``dense_pos``, ``blk_pos``: each dense row's
    (those over b, then those over a alone) and block row's place among all rows (-1:
    none); ``r``: the whitened residuals. A row's variance
    in the residual is ``1 - diag(H G^-1 H^T)``; rows without a variance (the phase
    splits) count as fully used.

    Returns:
        ``(sigma_vm_pu, sigma_va_deg, lnr, lnr_row)``: ``lnr`` -1 and ``lnr_row`` -1 where
        no measured row keeps ``omega_min`` of its variance.
    """
    nn = v.shape[0]
    kt = _lower_solve(lm, kb)  # K^T K is the Woodbury part of G_bb^-1
    k = kt.shape[0]
    na = ls.shape[0]
    nb = kt.shape[1]
    w = np.empty((nb, k + na))
    for i in range(nb):
        for c in range(k):
            w[i, c] = kt[c, i]
        for j in range(na):
            w[i, k + j] = xs[i, j]
    rows = sparse_node_rows(y_rows[0], y_rows[1], y_rows[2], y_rows[3], y_rows[4],
                            y_rows[5], y_rows[6], y_rows[7], y_rows[8], y_rows[9],
                            y_rows[10], b_inc[0], b_inc[1], b_inc[2], w, nn)
    inv3 = np.empty((inv.shape[0], 3), dtype=np.float32)
    for b in range(inv.shape[0]):
        inv3[b, 0] = inv[b, 0]
        inv3[b, 1] = inv[b, 2]
        inv3[b, 2] = inv[b, 1]
    sq_inv = np.dot(tv_sq, inv3).astype(np.float64)
    crr = np.empty(nn)
    cii = np.empty(nn)
    cri = np.empty(nn)
    node_covariance(rows, k, tv_a, ls, sq_inv, crr, cii, cri)
    svm = np.empty(nn)
    sva = np.empty(nn)
    for i in range(nn):
        vabs = max(abs(v[i]), 1e-12)
        c = v[i].real / vabs
        s = v[i].imag / vabs
        svm[i] = np.sqrt(max(c * c * crr[i] + 2.0 * c * s * cri[i] + s * s * cii[i], 0.0))
        sva[i] = np.degrees(np.sqrt(max(s * s * crr[i] - 2.0 * c * s * cri[i]
                                        + c * c * cii[i], 0.0)) / vabs)
    var_d = dense_row_variance(lm, ls, d_b, d_a, d0_a, xs)
    n_blk = blk_pos.shape[0]
    n = inv.shape[0]
    hx = np.empty((n_blk, na))
    for p in range(n_blk):
        for j in range(na):
            hx[p, j] = -ha[p, j]
    for i in range(on_rows.shape[0]):
        p = on_rows[i]
        b = blk[i]
        for j in range(na):
            hx[p, j] += h0[i] * xs[b, j] + h1[i] * xs[n + b, j]
    var_b = np.zeros(n_blk)
    block_row_variance(h0, h1, blk, on_rows, inv, kt, hx, ls, var_b)
    var = np.ones(r.shape[0])
    for i in range(dense_pos.shape[0]):
        if dense_pos[i] >= 0:
            var[dense_pos[i]] = var_d[i]
    for p in range(n_blk):
        var[blk_pos[p]] = var_b[p]
    lnr = -1.0
    lnr_row = -1
    for i in range(r.shape[0]):
        omega = 1.0 - var[i]
        if omega > omega_min and weight[i] > 0 and row_meas[i] >= 0:
            rn = abs(r[i]) / np.sqrt(omega)
            if rn > lnr:
                lnr = rn
                lnr_row = i
    return svm, sva, lnr, lnr_row


@njit(cache=True, nogil=True)
def structured_gain(u: np.ndarray, dtv: np.ndarray, el_cols: np.ndarray, pw_el: np.ndarray,
                    pw_row: np.ndarray, pq_target: np.ndarray, sc: np.ndarray,
                    split_a: np.ndarray, split_b: np.ndarray, split_k: np.ndarray,
                    sw: np.ndarray, tv_vm: np.ndarray, vm_target: np.ndarray,
                    vm_sc: np.ndarray, h_lin: np.ndarray, ent_row: np.ndarray,
                    ent_el: np.ndarray, ent_keep: np.ndarray, ent_pos: np.ndarray,
                    own_col: np.ndarray, ent_on_b: np.ndarray, ent_a_col: np.ndarray,
                    keep_el: np.ndarray, a_cplx: np.ndarray, n_blk_rows: int,
                    on_rows: np.ndarray, blk: np.ndarray, nblk: int, rows_b: np.ndarray,
                    rows_a: np.ndarray, b_idx: np.ndarray, a_idx: np.ndarray,
                    r_nl: np.ndarray, agg: np.ndarray, aggb: np.ndarray, wv: np.ndarray
                    ) -> tuple:
    """The structured gain at ``u``, from the rows' derivatives to its factorization.

    The entries' derivatives (:func:`nonlinear_terms`), the block rows
    (:func:`gain_rows`), the dense rows ``D`` (the phasor rows ``h_lin``, the magnitude
    rows, the phase splits' entries by :func:`dense_entry_rows`) and the pieces of
    :func:`structured_factor`: what some twenty NumPy operations and five kernels did
    between them, in one call. The dense rows are near-exact (``structural_sigma_pu``), so
    their couplings to other loads' currents, small in themselves, are not small against
    the other rows. ``keep_el``, ``own_col``: the kept entries' elements and
    their elements' current columns. ``r_nl``, ``agg``, ``aggb``, ``wv``: filled with
    :func:`nonlinear_terms` at ``u``, which the first chord iteration on this gain takes
    (:func:`chord_iterations`, ``fresh``).

    Returns:
        ``(d, ha, h0, h1, inv, d_b, d_a, d0_a, lm, kb, g_ab, x, ls, min_pivot)``.

    Raises:
        numpy.linalg.LinAlgError: as :func:`structured_factor`.
    """
    nu = u.shape[0]
    nv = vm_target.shape[0]
    k2 = split_a.shape[0]
    n_ent = ent_row.shape[0]
    alpha = np.empty(n_ent, dtype=np.complex128)
    beta = np.empty(n_ent, dtype=np.complex128)
    gamma = np.empty(nv, dtype=np.complex128)
    wv[:] = 0.0
    nonlinear_terms(u, np.dot(dtv, u), el_cols, pw_el, pw_row, pq_target, sc, split_a,
                    split_b, split_k, sw, tv_vm, vm_target, vm_sc, r_nl, alpha, beta, gamma,
                    agg, aggb, wv)
    hb0 = np.zeros(n_blk_rows)
    hb1 = np.zeros(n_blk_rows)
    ha = np.zeros((n_blk_rows, 2 * a_cplx.shape[0]))
    gain_rows(alpha, beta, ent_keep, ent_pos, own_col, ent_on_b, ent_a_col, keep_el, dtv,
              a_cplx, hb0, hb1, ha)
    nl0 = h_lin.shape[0]
    d = np.zeros((nl0 + nv + 2 * k2, 2 * nu))
    d[:nl0] = h_lin
    for i in range(nv):
        for j in range(nu):
            t = gamma[i] * tv_vm[i, j]  # the row is Re(conj(gamma tv) du) in real form
            d[nl0 + i, 2 * j] = t.real
            d[nl0 + i, 2 * j + 1] = -t.imag
    if k2:
        first = 2 * pw_el.shape[0]
        dense_entry_rows(alpha, beta, first, ent_row[first], ent_row, ent_el, dtv, el_cols,
                         d[nl0 + nv:])
    h0 = np.empty(on_rows.shape[0])
    h1 = np.empty(on_rows.shape[0])
    for i in range(on_rows.shape[0]):
        h0[i] = hb0[on_rows[i]]
        h1[i] = hb1[on_rows[i]]
    (inv, d_b, d_a, d0_a, lm, kb, g_ab, x, ls,
     min_pivot) = structured_factor(d, rows_b, rows_a, b_idx, a_idx, h0, h1, blk, nblk, ha,
                                    on_rows)
    return d, ha, h0, h1, inv, d_b, d_a, d0_a, lm, kb, g_ab, x, ls, min_pivot


@njit(cache=True, nogil=True)
def snapshot_rows(vals: np.ndarray, sigs: np.ndarray, lin_meas: np.ndarray,
                  power_meas: np.ndarray, vm_meas: np.ndarray, kw_per_pu: float) -> tuple:
    """A snapshot's targets and whitening from its values and sigmas (measurements x 2).

    Returns:
        ``(bad, beta, s_along, s_across, z_along, pq_target, pq_scale, vm_target,
        vm_scale)`` as :class:`grid.wls._Snapshot` holds them; ``bad`` marks the
        measurements with a non-finite value or sigma, or a sigma not above zero (where
        any is marked, the rows are empty).
    """
    n = vals.shape[0]
    bad = np.zeros(n, dtype=np.bool_)
    for k in range(n):
        for c in range(2):
            if not (np.isfinite(vals[k, c]) and np.isfinite(sigs[k, c]) and sigs[k, c] > 0.0):
                bad[k] = True
    if bad.any():  # no rows: a zero sigma would divide by zero (Numba raises there)
        lin_meas, power_meas, vm_meas = lin_meas[:0], power_meas[:0], vm_meas[:0]
    nl = lin_meas.shape[0]
    beta = np.empty(nl, dtype=np.complex128)
    s_along = np.empty(nl)
    s_across = np.empty(nl)
    z_along = np.empty(nl)
    for i in range(nl):
        m = lin_meas[i]
        mag = vals[m, 0]
        ang = np.radians(vals[m, 1])
        sm = sigs[m, 0]
        beta[i] = np.cos(ang) - 1j * np.sin(ang)
        s_along[i] = 1.0 / sm
        s_across[i] = 1.0 / max(mag * np.radians(sigs[m, 1]), 1e-3 * sm)
        z_along[i] = mag / sm
    npw = power_meas.shape[0]
    pq_target = np.empty((npw, 2))
    pq_scale = np.empty((npw, 2))
    for i in range(npw):
        for c in range(2):
            pq_target[i, c] = vals[power_meas[i], c] / kw_per_pu
            pq_scale[i, c] = kw_per_pu / sigs[power_meas[i], c]
    nv = vm_meas.shape[0]
    vm_target = np.empty(nv)
    vm_scale = np.empty(nv)
    for i in range(nv):
        vm_target[i] = vals[vm_meas[i], 0]
        vm_scale[i] = 1.0 / sigs[vm_meas[i], 0]
    return bad, beta, s_along, s_across, z_along, pq_target, pq_scale, vm_target, vm_scale


@njit(cache=True, nogil=True)
def start_state(v: np.ndarray, src: np.ndarray, nu: int, pq_target: np.ndarray,
                pw_row: np.ndarray, pw_count: np.ndarray, pw_el: np.ndarray,
                el_from: np.ndarray, el_to: np.ndarray, el_cols: np.ndarray,
                dtv_pw: np.ndarray, sweeps: int) -> np.ndarray:
    """The start of Gauss-Newton (real form) from node voltages ``v`` (see ``_start``)."""
    u = np.zeros(nu, dtype=np.complex128)
    for i in range(src.shape[0]):
        u[i] = v[src[i]]
    m = pw_el.shape[0]
    share = np.empty(m, dtype=np.complex128)
    u_el = np.empty(m, dtype=np.complex128)
    for i in range(m):
        r = pw_row[i]
        share[i] = (pq_target[r, 0] + 1j * pq_target[r, 1]) / pw_count[r]
        e = pw_el[i]
        u_el[i] = v[el_from[e]] - (v[el_to[e]] if el_to[e] >= 0 else 0.0)
    if m:
        for _ in range(sweeps):
            for i in range(m):
                if abs(u_el[i]) > 1e-6:
                    u[el_cols[pw_el[i]]] = np.conj(share[i] / u_el[i])
            u_el = np.dot(dtv_pw, u)  # the voltages those currents make
    x = np.empty(2 * nu)
    for j in range(nu):
        x[2 * j] = u[j].real
        x[2 * j + 1] = u[j].imag
    return x


@njit(cache=True, nogil=True)
def linear_rows(beta: np.ndarray, lin_u: np.ndarray, s_along: np.ndarray,
                s_across: np.ndarray, z_along: np.ndarray, weight: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """The phasor rows' whitened real Jacobian and targets (see ``_linear``).

    Row ``2i`` is phasor ``i`` along its measured direction (``beta``), ``2i + 1``
    across it.
    """
    nl, nu = lin_u.shape
    h = np.empty((2 * nl, 2 * nu))
    z = np.zeros(2 * nl)
    for i in range(nl):
        wa = s_along[i] * weight[2 * i]
        wc = s_across[i] * weight[2 * i + 1]
        for j in range(nu):
            a = beta[i] * lin_u[i, j]
            h[2 * i, 2 * j] = a.real * wa
            h[2 * i, 2 * j + 1] = -a.imag * wa
            h[2 * i + 1, 2 * j] = a.imag * wc
            h[2 * i + 1, 2 * j + 1] = a.real * wc
        z[2 * i] = z_along[i] * weight[2 * i]
    return h, z


@njit(cache=True, nogil=True)
def carried_residual(r_lin: np.ndarray, r_nl: np.ndarray, d: np.ndarray, dx: np.ndarray,
                     npw: int, blk_pos: np.ndarray, on_rows: np.ndarray, blk: np.ndarray,
                     h0: np.ndarray, h1: np.ndarray, ha: np.ndarray, b_idx: np.ndarray,
                     a_idx: np.ndarray) -> tuple[np.ndarray, float]:
    """The residuals after the last update ``dx``, carried over linearly, and their square.

    ``r_lin``, ``r_nl``: the phasor and nonlinear rows' residuals before it; the dense
    rows ``d`` (phasor rows, then the nonlinear rows from the magnitude rows on) and the
    block rows (``h0``, ``h1`` on their own load's current, ``ha`` on a) take it back.
    """
    nl0 = r_lin.shape[0]
    nblk = b_idx.shape[0] // 2
    r = np.empty(nl0 + r_nl.shape[0])
    r[:nl0] = r_lin
    r[nl0:] = r_nl
    dense = np.dot(d, dx)
    for i in range(nl0):
        r[i] -= dense[i]
    for i in range(nl0, d.shape[0]):
        r[2 * npw + i] -= dense[i]
    xa = np.empty(a_idx.shape[0])
    for j in range(a_idx.shape[0]):
        xa[j] = dx[a_idx[j]]
    ha_dx = np.dot(ha, xa)
    for p in range(blk_pos.shape[0]):
        r[blk_pos[p]] -= ha_dx[p]
    for i in range(on_rows.shape[0]):
        b = blk[i]
        r[blk_pos[on_rows[i]]] -= h0[i] * dx[b_idx[b]] + h1[i] * dx[b_idx[nblk + b]]
    return r, np.dot(r, r)


@njit(cache=True, nogil=True)
def ruiz_equilibrated(indptr: np.ndarray, indices: np.ndarray, data: np.ndarray,
                      sweeps: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Symmetric Ruiz equilibration of a symmetric CSC matrix ``A``.

    Each sweep divides ``d`` by the square root of every row's largest ``|d_i a_ij d_j|``
    (rows without entries keep theirs). Returns ``d``, the data of ``D A D`` in ``A``'s
    own pattern (used by :class:`grid.wls.SparseWlsEstimator`'s augmented system) and
    ``D A D``'s infinity norm (the largest row sum of magnitudes, summed in the data's
    order).
    """
    n = indptr.shape[0] - 1
    d = np.ones(n)
    mx = np.empty(n)
    for _ in range(sweeps):
        mx[:] = 0.0
        for j in range(n):
            dj = d[j]
            for p in range(indptr[j], indptr[j + 1]):
                i = indices[p]
                v = abs(data[p]) * d[i] * dj
                if v > mx[i]:
                    mx[i] = v
        for i in range(n):
            if mx[i] > 0.0:
                d[i] /= np.sqrt(mx[i])
    out = np.empty(data.shape[0])
    row_sum = np.zeros(n)
    for j in range(n):
        for p in range(indptr[j], indptr[j + 1]):
            out[p] = data[p] * d[indices[p]] * d[j]
            row_sum[indices[p]] += abs(out[p])
    return d, out, row_sum.max() if n else 0.0


@njit(cache=True, nogil=True)
def sparse_rows(u: np.ndarray, weight: np.ndarray, nnz: int,
                lin_i: np.ndarray, lin_j: np.ndarray, lin_c: np.ndarray, n_lin: int,
                beta: np.ndarray, s_along: np.ndarray, s_across: np.ndarray,
                z_along: np.ndarray,
                pw_el: np.ndarray, pw_row: np.ndarray, el_from: np.ndarray, el_to: np.ndarray,
                el_cols: np.ndarray, pq_target: np.ndarray, pq_scale: np.ndarray,
                vm_node: np.ndarray, vm_target: np.ndarray, vm_scale: np.ndarray,
                split_a: np.ndarray, split_b: np.ndarray, split_k: np.ndarray,
                structural_sigma: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The sparse formulation's whitened Jacobian (COO) and residual at ``u``.

    :meth:`grid.wls.SparseWlsEstimator._rows`: phasor rows, power rows (``dS = conj(I)
    dU + U conj(dI)`` of each measured load's elements), magnitude rows and the phase
    splits' rows ``S_a g(|U_b|) - S_b g(|U_a|)``, in that order, each row's entries in
    a fixed order, so the entries' places are the same at every call.
    """
    nl0 = 2 * n_lin
    npw = pq_target.shape[0]
    nv = vm_node.shape[0]
    k2 = split_a.shape[0]
    n_rows = nl0 + 2 * npw + nv + 2 * k2
    rr = np.empty(nnz, dtype=np.int64)
    cc = np.empty(nnz, dtype=np.int64)
    vv = np.empty(nnz)
    res = np.empty(n_rows)
    p = 0
    # phasor rows: four entries per coefficient, in four groups
    ne_lin = lin_i.shape[0]
    c = np.empty(ne_lin, dtype=np.complex128)
    for e in range(ne_lin):
        c[e] = beta[lin_i[e]] * lin_c[e]
    for g in range(4):
        for e in range(ne_lin):
            i, j = lin_i[e], lin_j[e]
            sa = s_along[i] * weight[2 * i]
            sx = s_across[i] * weight[2 * i + 1]
            rr[p] = 2 * i + (g >> 1)
            cc[p] = 2 * j + (g & 1)
            if g == 0:
                vv[p] = c[e].real * sa
            elif g == 1:
                vv[p] = -c[e].imag * sa
            elif g == 2:
                vv[p] = c[e].imag * sx
            else:
                vv[p] = c[e].real * sx
            p += 1
    lin_re = np.zeros(n_lin)
    lin_im = np.zeros(n_lin)
    for e in range(ne_lin):
        z = c[e] * u[lin_j[e]]
        lin_re[lin_i[e]] += z.real
        lin_im[lin_i[e]] += z.imag
    for i in range(n_lin):
        w0, w1 = weight[2 * i], weight[2 * i + 1]
        res[2 * i] = z_along[i] * w0 - lin_re[i] * s_along[i] * w0
        res[2 * i + 1] = -lin_im[i] * s_across[i] * w1
    # power rows
    off = nl0
    if npw:
        n_el = pw_el.shape[0]
        vol = np.empty(n_el, dtype=np.complex128)
        cur = np.empty(n_el, dtype=np.complex128)
        s_re = np.zeros(npw)
        s_im = np.zeros(npw)
        for e in range(n_el):
            vol[e], cur[e] = _element_vi(u, pw_el[e], el_from, el_to, el_cols)
            s = vol[e] * np.conj(cur[e])
            s_re[pw_row[e]] += s.real
            s_im[pw_row[e]] += s.imag
        p = _element_rows(pw_el, vol, cur, el_from, el_to, el_cols, pw_row, off, weight,
                          pq_scale, rr, cc, vv, p)
        for k in range(npw):
            res[off + 2 * k] = (pq_target[k, 0] - s_re[k]) * (pq_scale[k, 0] * weight[off + 2 * k])
            res[off + 2 * k + 1] = ((pq_target[k, 1] - s_im[k])
                                    * (pq_scale[k, 1] * weight[off + 2 * k + 1]))
        off += 2 * npw
    # magnitude rows
    for g in range(2):
        for k in range(nv):
            vn = u[vm_node[k]]
            va = max(abs(vn), 1e-12)
            sc_v = vm_scale[k] * weight[off + k]
            rr[p] = off + k
            cc[p] = 2 * vm_node[k] + g
            vv[p] = (vn.real / va if g == 0 else vn.imag / va) * sc_v
            p += 1
    for k in range(nv):
        vn = u[vm_node[k]]
        res[off + k] = (vm_target[k] - max(abs(vn), 1e-12)) * (vm_scale[k] * weight[off + k])
    off += nv
    # phase splits
    if k2:
        p = _split_rows(u, weight[off:], off, split_a, split_b, split_k, structural_sigma,
                        el_from, el_to, el_cols, rr, cc, vv, res, p)
    return rr[:p], cc[:p], vv[:p], res


@njit(cache=True, nogil=True, inline="always")
def _element_vi(u: np.ndarray, el: int, el_from: np.ndarray, el_to: np.ndarray,
                el_cols: np.ndarray) -> tuple[complex, complex]:
    a, b = el_from[el], el_to[el]
    vol = u[a] - (u[b] if b >= 0 else 0.0)
    return vol, u[el_cols[el]]


@njit(cache=True, nogil=True)
def _element_dq(vol: complex, cur: complex, g: int) -> tuple[float, float]:
    """(dP, dQ) of an element's power on its column group ``g`` (see ``_element_col``)."""
    ir, ii, ur, ui = cur.real, cur.imag, vol.real, vol.imag
    if g == 0:
        return ir, -ii
    if g == 1:
        return ii, ir
    if g == 2:
        return -ir, ii
    if g == 3:
        return -ii, -ir
    if g == 4:
        return ur, ui
    return ui, -ur


@njit(cache=True, nogil=True)
def _element_col(el: int, g: int, el_from: np.ndarray, el_to: np.ndarray,
                 el_cols: np.ndarray) -> int:
    """Column group ``g`` of an element: V_a (re, im), V_b (re, im), I (re, im); -1: none."""
    if g < 2:
        return 2 * el_from[el] + g
    if g < 4:
        b = el_to[el]
        return 2 * b + g - 2 if b >= 0 else -1
    return 2 * el_cols[el] + g - 4


@njit(cache=True, nogil=True)
def _element_entry(el: int, vol: complex, cur: complex, g: int, q: int,
                   el_from: np.ndarray, el_to: np.ndarray, el_cols: np.ndarray
                   ) -> tuple[int, float]:
    """(column, derivative) of an element's power in column group ``g``.

    The derivative is of P (``q`` 0) or Q (``q`` 1) at the element's voltage and current;
    the column is -1 where the element has none in the group (no node b).
    """
    col = _element_col(el, g, el_from, el_to, el_cols)
    if col < 0:
        return -1, 0.0
    dp, dq = _element_dq(vol, cur, g)
    return col, (dp if q == 0 else dq)


@njit(cache=True, nogil=True)
def _element_rows(els: np.ndarray, vol: np.ndarray, cur: np.ndarray, el_from: np.ndarray,
                  el_to: np.ndarray, el_cols: np.ndarray, row: np.ndarray, off: int,
                  weight: np.ndarray, pq_scale: np.ndarray, rr: np.ndarray, cc: np.ndarray,
                  vv: np.ndarray, p: int) -> int:
    """The power rows' entries: per column group, every element's P entry, then its Q.

    ``vol``, ``cur``: each of ``els``'s voltage and current.
    """
    for g in range(6):
        for q in range(2):
            for e in range(els.shape[0]):
                col, d = _element_entry(els[e], vol[e], cur[e], g, q, el_from, el_to, el_cols)
                if col < 0:
                    continue
                k = row[e]
                rr[p] = off + 2 * k + q
                cc[p] = col
                vv[p] = d * (pq_scale[k, q] * weight[off + 2 * k + q])
                p += 1
    return p


@njit(cache=True, nogil=True)
def _split_rows(u: np.ndarray, w: np.ndarray, off: int, split_a: np.ndarray,
                split_b: np.ndarray, split_k: np.ndarray, sigma: float, el_from: np.ndarray,
                el_to: np.ndarray, el_cols: np.ndarray, rr: np.ndarray, cc: np.ndarray,
                vv: np.ndarray, res: np.ndarray, p: int) -> int:
    """Rows ``F = S_a g(|U_b|) - S_b g(|U_a|)`` (P and Q) of the phase splits."""
    k2 = split_a.shape[0]
    vol = np.empty((2, k2), dtype=np.complex128)  # each side's element voltage
    cur = np.empty((2, k2), dtype=np.complex128)  # and current
    pq = np.empty((2, k2, 2))  # and power (P, Q)
    absu = np.empty((2, k2))
    gx = np.empty((2, k2, 2))  # |U| ** k
    dgx = np.empty((2, k2, 2))  # k |U| ** (k - 1)
    for side in range(2):
        els = split_a if side == 0 else split_b
        for e in range(k2):
            vol[side, e], cur[side, e] = _element_vi(u, els[e], el_from, el_to, el_cols)
            s = vol[side, e] * np.conj(cur[side, e])
            pq[side, e, 0] = s.real
            pq[side, e, 1] = s.imag
            a = max(abs(vol[side, e]), 1e-12)
            absu[side, e] = a
            for q in range(2):
                kx = split_k[e, q]
                gx[side, e, q] = a ** kx
                dgx[side, e, q] = kx * a ** (kx - 1)
    for side in range(2):
        els = split_a if side == 0 else split_b
        for g in range(6):
            for q in range(2):
                for e in range(k2):
                    v = vol[side, e]
                    col, d = _element_entry(els[e], v, cur[side, e], g, q, el_from, el_to,
                                            el_cols)
                    if col < 0:
                        continue
                    # dS: S_a's derivative times g(|U_b|), S_b's times -g(|U_a|)
                    val = d * (gx[1, e, q] if side == 0 else -gx[0, e, q])
                    if g < 4:  # d|U| = (Ur dUr + Ui dUi) / |U| on node a, minus on node b
                        du = (v.real if g % 2 == 0 else v.imag) / absu[side, e]
                        if g >= 2:
                            du = -du
                        val += du * ((-pq[1, e, q]) * dgx[0, e, q] if side == 0
                                     else pq[0, e, q] * dgx[1, e, q])
                    rr[p] = off + 2 * e + q
                    cc[p] = col
                    vv[p] = val * (w[2 * e + q] / sigma)
                    p += 1
    for e in range(k2):
        for q in range(2):
            fs = pq[0, e, q] * gx[1, e, q] - pq[1, e, q] * gx[0, e, q]
            res[off + 2 * e + q] = -(fs * (w[2 * e + q] / sigma))
    return p


# --- the covariance's diagonal blocks from a sparse LU (selected inversion) -----------------


@njit(cache=True, nogil=True)
def _reach(r: int, j: int, mark: np.ndarray, work: np.ndarray, top: int) -> int:
    """Push row ``r`` on the stack ``work`` unless column ``j``'s search has seen it."""
    if mark[r] != j:
        mark[r] = j
        work[top] = r
        top += 1
    return top


@njit(cache=True, nogil=True)
def symbolic_lu(b_ptr: np.ndarray, b_idx: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The patterns of ``L`` (strictly lower) and ``U`` (upper) of ``B = L U``, no pivoting.

    From ``B``'s pattern alone (CSC): column ``j``'s entries are the reach of ``B[:, j]``
    through the earlier columns of ``L`` (Gilbert and Peierls). Numerical zeros stay in
    it, which SuperLU's ``L`` and ``U`` leave out; :func:`selected_inverse` needs them.
    The searches follow symmetrically pruned columns (Eisenstat and Liu): where ``U[k, j]``
    and ``L[j, k]`` are both in the pattern, ``L[:, k]``'s rows past ``j`` are reached
    through ``j``, so later searches leave them out of column ``k``. The pattern is the
    same; on IEEE 8500's exact-constraint matrix (43,564 columns) it is found in 100 ms
    instead of 380.
    Returns ``(l_ptr, l_idx, u_ptr, u_idx)``, both CSC with sorted rows.
    """
    n = b_ptr.shape[0] - 1
    l_ptr = np.zeros(n + 1, np.int64)
    u_ptr = np.zeros(n + 1, np.int64)
    l_idx = np.empty(2 * b_idx.shape[0] + n, np.int64)
    u_idx = np.empty(2 * b_idx.shape[0] + n, np.int64)
    l_end = np.empty(n, np.int64)  # where column k's searched rows end, pruned or not
    nl = 0
    nu = 0
    mark = np.full(n, -1, np.int64)
    work = np.empty(n, np.int64)
    found = np.empty(n, np.int64)
    for j in range(n):
        top = 0
        nf = 0
        for p in range(b_ptr[j], b_ptr[j + 1]):
            top = _reach(b_idx[p], j, mark, work, top)
        while top > 0:
            top -= 1
            k = work[top]
            found[nf] = k
            nf += 1
            if k < j:
                for p in range(l_ptr[k], l_end[k]):
                    top = _reach(l_idx[p], j, mark, work, top)
        col = found[:nf]
        col.sort()
        for q in range(nf):
            r = col[q]
            if r <= j:
                if nu == u_idx.shape[0]:
                    u_idx = np.concatenate((u_idx, np.empty(u_idx.shape[0], np.int64)))
                u_idx[nu] = r
                nu += 1
            else:
                if nl == l_idx.shape[0]:
                    l_idx = np.concatenate((l_idx, np.empty(l_idx.shape[0], np.int64)))
                l_idx[nl] = r
                nl += 1
        l_ptr[j + 1] = nl
        u_ptr[j + 1] = nu
        l_end[j] = nl
        for p in range(u_ptr[j], u_ptr[j + 1]):
            k = u_idx[p]
            if k < j and l_end[k] == l_ptr[k + 1]:  # U[k, j], and L[:, k] not pruned yet
                q = _after(l_ptr, l_idx, k, j)  # rows are sorted: L[j, k] is just before
                if q > l_ptr[k] and l_idx[q - 1] == j:
                    l_end[k] = q
    return l_ptr, l_idx[:nl].copy(), u_ptr, u_idx[:nu].copy()


@njit(cache=True, nogil=True)
def on_pattern(ptr: np.ndarray, idx: np.ndarray, f_ptr: np.ndarray, f_idx: np.ndarray,
               f_val: np.ndarray, lower: bool) -> tuple[np.ndarray, bool]:
    """A factor's values placed on its whole pattern (both CSC, rows sorted).

    Takes the factor's strictly lower entries (``lower``) or its upper ones. Returns the
    values, zero where the factor has no entry, and False if an entry lies outside the
    pattern.
    """
    out = np.zeros(idx.shape[0])
    for j in range(ptr.shape[0] - 1):
        q = ptr[j]
        for p in range(f_ptr[j], f_ptr[j + 1]):
            r = f_idx[p]
            if (r > j) != lower:
                continue
            while q < ptr[j + 1] and idx[q] < r:
                q += 1
            if q == ptr[j + 1] or idx[q] != r:
                return out, False
            out[q] = f_val[p]
    return out, True


@njit(cache=True, nogil=True)
def _find(ptr: np.ndarray, idx: np.ndarray, r: int, c: int) -> int:
    """The position of ``(r, c)`` in a CSR pattern with sorted columns, or -1."""
    lo = ptr[r]
    hi = ptr[r + 1] - 1
    while lo <= hi:
        mid = (lo + hi) // 2
        x = idx[mid]
        if x == c:
            return mid
        if x < c:
            lo = mid + 1
        else:
            hi = mid - 1
    return -1


@njit(cache=True, nogil=True)
def _after(ptr: np.ndarray, idx: np.ndarray, r: int, c: int) -> int:
    """The first position in row ``r`` of a CSR pattern (sorted columns) past column ``c``."""
    lo = ptr[r]
    hi = ptr[r + 1]
    while lo < hi:
        mid = (lo + hi) // 2
        if idx[mid] <= c:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(cache=True, nogil=True)
def selected_inverse(l_ptr: np.ndarray, l_idx: np.ndarray, l_val: np.ndarray,
                     u_ptr: np.ndarray, u_idx: np.ndarray, u_val: np.ndarray,
                     s_ptr: np.ndarray, s_idx: np.ndarray) -> tuple[np.ndarray, int]:
    """``Z = (L U)^-1`` on the pattern ``S`` of ``(L + U)^T`` (Erisman and Tinney).

    With ``U = D U'`` (``U'`` unit upper), ``Z = D^-1 L^-1 + (I - U') Z`` gives each
    ``Z_ij`` with ``i <= j`` from ``Z``'s entries below and right of it, and
    ``Z = U^-1 + Z (I - L)`` each ``Z_ij`` with ``i > j``; on a factor's whole pattern
    (:func:`symbolic_lu`) those entries lie in ``S`` again, so the recurrences, run from
    the last index back, need nothing outside it. Each sum walks the rows of ``S`` it
    reads against a scatter of the factor's row or column (no search).

    Args:
        l_ptr: ``L``'s column pointers (unit lower, CSC: the strictly lower entries).
        l_idx: its rows.
        l_val: its values.
        u_ptr: ``U``'s row pointers (CSR, the diagonal in each row).
        u_idx: its columns.
        u_val: its values.
        s_ptr: ``S``'s row pointers (CSR, sorted columns, the diagonal included).
        s_idx: its columns.

    Returns:
        ``Z``'s values on ``S``, and how many entries of ``S``'s row ``i`` the
        recurrences could not place (0 on a whole pattern).
    """
    n = s_ptr.shape[0] - 1
    z = np.zeros(s_idx.shape[0])
    slot = np.full(n, -1, np.int64)
    lval = np.zeros(n)
    acc = np.zeros(n)
    zcol = np.zeros(n)
    missing = 0
    for i in range(n - 1, -1, -1):
        d = 0.0
        for p in range(u_ptr[i], u_ptr[i + 1]):
            if u_idx[p] == i:
                d = u_val[p]
        # S's row i: U's column i (columns <= i), then L's column i (> i), in order
        n_up = s_ptr[i + 1] - s_ptr[i] - (l_ptr[i + 1] - l_ptr[i])
        for q in range(l_ptr[i], l_ptr[i + 1]):
            j = l_idx[q]
            slot[j] = q - l_ptr[i]
            lval[j] = l_val[q]
            acc[q - l_ptr[i]] = 0.0
        # one walk of each row k of S with U_ik != 0 (k > i), right of column i, gives
        # column i below the diagonal, Z_ki = -sum_c Z_kc L_ci, and its share of row i
        # right of the diagonal, Z_ij = -sum_k U_ik Z_kj / d (j with L_ji != 0)
        diag = 0.0
        for p in range(u_ptr[i], u_ptr[i + 1]):
            k = u_idx[p]
            if k <= i:
                continue
            uk = u_val[p]
            t = 0.0
            for e in range(_after(s_ptr, s_idx, k, i), s_ptr[k + 1]):
                c = s_idx[e]
                sl = slot[c]
                if sl >= 0:
                    t += z[e] * lval[c]
                    acc[sl] += uk * z[e]
            zcol[k] = -t
            diag += uk * zcol[k]
        base = s_ptr[i] + n_up
        for q in range(l_ptr[i], l_ptr[i + 1]):
            z[base + q - l_ptr[i]] = -acc[q - l_ptr[i]] / d
            slot[l_idx[q]] = -1
        # place column i's entries in their rows of S, and the diagonal
        for p in range(u_ptr[i], u_ptr[i + 1]):
            r = u_idx[p]
            if r <= i:
                continue
            pos = _find(s_ptr, s_idx, r, i)
            if pos < 0:
                missing += 1
            else:
                z[pos] = zcol[r]
        pos = _find(s_ptr, s_idx, i, i)
        if pos < 0:
            missing += 1
        else:
            z[pos] = (1.0 - diag) / d
    return z, missing


# --- Gauss-Newton on the structured gain ---------------------------------------------------

CHORD_DOUBT = 5  # a load block not positive definite, or a small first pivot


@njit(cache=True, nogil=True)
def structured_iterations(x: np.ndarray, max_it: int, keep_pu: float, tol_pu: float,
                          diverged_pu: float, memory: int, pivot_tol: float,
                          dtv: np.ndarray, el_cols: np.ndarray, pw_el: np.ndarray,
                          pw_row: np.ndarray, pq_target: np.ndarray, sc: np.ndarray,
                          split_a: np.ndarray, split_b: np.ndarray, split_k: np.ndarray,
                          sw: np.ndarray, tv_vm: np.ndarray, vm_target: np.ndarray,
                          vm_sc: np.ndarray, h_lin: np.ndarray, z_lin: np.ndarray,
                          ent_row: np.ndarray, ent_el: np.ndarray, tv: np.ndarray,
                          part: tuple, n_blk_rows: int, nblk: int, r_nl: np.ndarray,
                          r_lin: np.ndarray, dx: np.ndarray) -> tuple:
    """Gauss-Newton from ``x`` (in place) on structured gains, until it converges.

    A gain (:func:`structured_gain`) at the start and again while the updates are large
    (:func:`chord_iterations` stops above ``keep_pu``): once they are small the rate is
    the structured gain's own (what it leaves out), which a new gain at a nearby point
    would not change. ``part``: the partition's arrays as
    :func:`structured_estimate` takes them. ``r_nl``, ``r_lin``, ``dx``: as
    :func:`chord_iterations` leaves them.

    Returns:
        ``(status, iteration, step, *gain)``: a ``CHORD_*`` status (``CHORD_DOUBT``
        where a load block is not positive definite or the first gain's smallest scaled
        pivot is below ``pivot_tol``: the exact gain decides; ``CHORD_EXHAUSTED`` once
        ``max_it`` is reached) and the last gain's pieces (see :func:`structured_gain`).

    Raises:
        numpy.linalg.LinAlgError: as :func:`structured_factor`.
    """
    (ent_keep, ent_pos, own_col, ent_on_b, ent_a_col, keep_el, a_cplx, on_rows, blk_of,
     rows_b, rows_a, b_idx, a_idx) = part[:13]
    ne = dtv.shape[0]
    agg = np.empty(ne, dtype=np.complex128)
    aggb = np.empty(ne, dtype=np.complex128)
    wv = np.empty(dtv.shape[1], dtype=np.complex128)
    it = 1
    while True:
        gain = structured_gain(
            x.view(np.complex128), dtv, el_cols, pw_el, pw_row, pq_target, sc, split_a,
            split_b, split_k, sw, tv_vm, vm_target, vm_sc, h_lin, ent_row, ent_el, ent_keep,
            ent_pos, own_col, ent_on_b, ent_a_col, keep_el, a_cplx, n_blk_rows, on_rows,
            blk_of, nblk, rows_b, rows_a, b_idx, a_idx, r_nl, agg, aggb, wv)
        inv, lm, kb, g_ab, xs, ls, min_pivot = (gain[4], gain[8], gain[9], gain[10],
                                                gain[11], gain[12], gain[13])
        if min_pivot < 0.0 or (min_pivot < pivot_tol and it == 1):
            return (CHORD_DOUBT, it, np.inf) + gain  # noqa: RUF005 (Numba's tuple sum)
        it, step, status = chord_iterations(
            x, it, max_it, keep_pu, tol_pu, diverged_pu, memory, dtv, el_cols, pw_el, pw_row,
            pq_target, sc, split_a, split_b, split_k, sw, tv_vm, vm_target, vm_sc, h_lin,
            z_lin, b_idx, a_idx, inv, kb, lm, g_ab, xs, ls, tv, r_nl, r_lin, dx, agg, aggb,
            wv, True)
        if status == CHORD_REGAIN and it >= max_it:
            status = CHORD_EXHAUSTED
        if status != CHORD_REGAIN:
            return (status, it, step) + gain  # noqa: RUF005
        it += 1


# --- one estimate in one call -----------------------------------------------------------------

FUSED_DONE = 0
FUSED_BAD_INPUT = 1  # a non-finite value or a sigma not above zero
FUSED_ELSEWHERE = 2  # the structured gain does not settle it: the estimator's own path does


@njit(cache=True, nogil=True)
def structured_estimate(values: np.ndarray, sigmas: np.ndarray, v_start: np.ndarray,
                        lay: tuple, part: tuple, ints: tuple, reals: tuple) -> tuple:
    """One snapshot's estimate on the structured gain, from its numbers to its statistics.

    The kernels ``WlsEstimator.estimate`` calls one after another where every row is
    active (no bad data removed yet), in the same order on the same arguments:
    :func:`snapshot_rows`, :func:`start_state`, :func:`linear_rows`, then
    :func:`structured_gain` and :func:`chord_iterations` until they converge,
    :func:`carried_residual` and :func:`structured_statistics`. What their Python calls
    cost between them (the snapshot's arrays, the gain's fourteen pieces boxed twice, some
    forty attribute reads) was a fifth of an estimate (IEEE 123, timed side by side in one
    process; ``dsse bench --only wls`` times the estimate).

    Args:
        values: the measurements' values, in the layout's order.
        sigmas: their sigmas.
        v_start: complex node voltages to start from.
        lay: the estimator's layout arrays (see ``WlsEstimator._fused``).
        part: the all-rows partition's arrays.
        ints: ``(n_meas, nu, sweeps, max_iterations, memory, n_blk_rows, nblk,
            covariance)``; ``covariance`` 0: no statistics (empty sigmas, ``lnr_row`` -1).
        reals: ``(kw_per_pu, keep_pu, tolerance_pu, diverged_pu, structural_sigma_pu,
            pivot_tolerance, omega_min)``.

    Returns:
        ``(status, x, iterations, objective, v, sigma_vm_pu, sigma_va_deg, lnr,
        lnr_row)``; with a status other than ``FUSED_DONE`` only the status holds.

    Raises:
        numpy.linalg.LinAlgError: as :func:`structured_factor` (the estimator's own path
            then decides).
    """
    (lin_meas, power_meas, vm_meas, value_slots, sigma_slots, src, pw_row, pw_count, pw_el,
     el_from, el_to, el_cols, dtv_pw, lin_u, dtv, split_a, split_b, split_k, tv_vm, ent_row,
     ent_el, tv, row_meas) = lay
    on_rows, blk_of, b_idx, a_idx = part[7], part[8], part[11], part[12]
    blk_pos, dense_pos, tv_sq, tv_a, y_rows, b_inc = part[13:]
    n_meas, nu, sweeps, max_it, memory, n_blk_rows, nblk, covariance = ints
    kw_per_pu, keep_pu, tol_pu, diverged_pu, sigma_s, pivot_tol, omega_min = reals
    empty = np.empty(0)
    no_v = np.empty(0, dtype=np.complex128)
    none = (FUSED_ELSEWHERE, empty, 0, 0.0, no_v, empty, empty, -1.0, -1)
    vals = np.zeros(2 * n_meas)
    sigs = np.ones(2 * n_meas)
    for i in range(value_slots.shape[0]):
        vals[value_slots[i]] = values[i]
    for i in range(sigma_slots.shape[0]):
        sigs[sigma_slots[i]] = sigmas[i]
    (bad, beta, s_along, s_across, z_along, pq_target, pq_scale, vm_target,
     vm_scale) = snapshot_rows(vals.reshape(-1, 2), sigs.reshape(-1, 2), lin_meas,
                               power_meas, vm_meas, kw_per_pu)
    if bad.any():
        return FUSED_BAD_INPUT, empty, 0, 0.0, no_v, empty, empty, -1.0, -1
    x = start_state(v_start, src, nu, pq_target, pw_row, pw_count, pw_el, el_from, el_to,
                    el_cols, dtv_pw, sweeps)
    nl0 = 2 * lin_meas.shape[0]
    n_rows = nl0 + 2 * power_meas.shape[0] + vm_meas.shape[0] + 2 * split_a.shape[0]
    weight = np.ones(n_rows)
    h_lin, z_lin = linear_rows(beta, lin_u, s_along, s_across, z_along, weight[:nl0])
    npw = power_meas.shape[0]
    nv = vm_meas.shape[0]
    k2 = split_a.shape[0]
    # the whitening of every active row: the Python path's products with weight 1
    sc = pq_scale * 1.0
    sw = np.full((k2, 2), 1.0 / sigma_s)
    vm_sc = vm_scale * 1.0
    r_nl = np.empty(2 * npw + nv + 2 * k2)
    r_lin = np.empty(nl0)
    dx = np.empty(2 * nu)
    (status, it, _step, d, ha, h0, h1, inv, d_b, d_a, d0_a, lm, kb, _g_ab, xs, ls,
     _pivot) = structured_iterations(
        x, max_it, keep_pu, tol_pu, diverged_pu, memory, pivot_tol, dtv, el_cols, pw_el,
        pw_row, pq_target, sc, split_a, split_b, split_k, sw, tv_vm, vm_target, vm_sc, h_lin,
        z_lin, ent_row, ent_el, tv, part, n_blk_rows, nblk, r_nl, r_lin, dx)
    if status != CHORD_CONVERGED:
        return none  # doubt, not finite, diverged, not converged: the Python path says which
    r, objective = carried_residual(r_lin, r_nl, d, dx, npw, blk_pos, on_rows, blk_of, h0,
                                    h1, ha, b_idx, a_idx)
    v = np.dot(tv, x.view(np.complex128))
    if not covariance:
        return FUSED_DONE, x, it, objective, v, empty, empty, -1.0, -1
    svm, sva, lnr, lnr_row = structured_statistics(
        v, y_rows, b_inc, kb, xs, inv, tv_sq, tv_a, ls, lm, d_b, d_a, d0_a, h0, h1, blk_of,
        on_rows, ha, dense_pos, blk_pos, r, weight, row_meas, omega_min)
    return FUSED_DONE, x, it, objective, v, svm, sva, lnr, lnr_row
