"""The structured gain's compiled kernels against the NumPy formulas they replace."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla

from grid import _wls_kernels as kern


def _case(k: int, n: int, na: int, k0: int = 0, seed: int = 0):
    """Dense rows over 2n b and na a coordinates (the last ``k0`` over a alone), two power
    rows a block, block rows."""
    rng = np.random.default_rng(seed)
    nb = 2 * n
    d = rng.standard_normal((k + k0, nb + na))
    b_idx = rng.permutation(nb + na)[:nb].astype(np.int64)
    a_idx = np.setdiff1d(np.arange(nb + na), b_idx).astype(np.int64)
    d[k:, b_idx] = 0.0
    rows_b = np.arange(k, dtype=np.int64)
    rows_a = np.arange(k, k + k0, dtype=np.int64)
    blk = np.repeat(np.arange(n), 2).astype(np.int64)
    h0, h1 = rng.standard_normal(2 * n), rng.standard_normal(2 * n)
    on_rows = np.arange(2 * n, dtype=np.int64)
    ha = rng.standard_normal((2 * n, na))
    return d, rows_b, rows_a, b_idx, a_idx, h0, h1, blk, n, ha, on_rows


def _reference(d, rows_b, rows_a, b_idx, a_idx, h0, h1, blk, n, ha, on_rows):
    """The pieces as NumPy and SciPy compute them (the formulas of ``_StructuredGain``)."""
    inv = np.empty((n, 3))
    kern.block_inverse(h0, h1, blk, n, inv)
    d_b, d_a = d[rows_b][:, b_idx], d[rows_b][:, a_idx]
    d0_a = d[rows_a][:, a_idx]
    kb = np.empty_like(d_b)
    kern.apply_binv(d_b, inv, kb)
    lm = np.linalg.cholesky(np.eye(len(d_b)) + kb @ d_b.T)
    kt = sla.solve_triangular(lm, kb, lower=True)  # K, with G_bb^-1 = B^-1 - K^T K
    g_ab = d_a.T @ d_b
    kern.add_block_coupling(ha, on_rows, blk, h0, h1, n, g_ab)
    g_aa = d_a.T @ d_a + ha.T @ ha + d0_a.T @ d0_a
    gb = np.empty_like(g_ab)
    kern.apply_binv(g_ab, inv, gb)
    x = gb.T - kt.T @ (kt @ g_ab.T)
    s = g_aa - g_ab @ x
    ls = np.linalg.cholesky((s + s.T) / 2)
    return inv, d_b, d_a, d0_a, lm, kb, g_ab, x, ls


def _dense_gain(d, b_idx, a_idx, h0, h1, blk, n, ha, on_rows):
    """The gain the pieces factorize, written out over (b, a): block rows and dense rows."""
    nb = 2 * n
    h = np.zeros((ha.shape[0], nb + ha.shape[1]))
    h[on_rows, blk] = h0
    h[on_rows, n + blk] = h1
    h[:, nb:] = ha
    dd = np.hstack([d[:, b_idx], d[:, a_idx]])
    return h.T @ h + dd.T @ dd, dd


@pytest.mark.parametrize(("k", "n", "na", "k0"),
                         [(1, 3, 0, 0), (4, 5, 0, 0), (4, 5, 2, 0), (12, 40, 6, 0),
                          (4, 5, 2, 3), (12, 40, 6, 6)])
def test_structured_factor_is_the_numpy_formulas(k: int, n: int, na: int, k0: int) -> None:
    case = _case(k, n, na, k0)
    got = kern.structured_factor(*case)
    want = _reference(*case)
    assert got[-1] > 0  # a positive scaled pivot
    for g, w in zip(got[:9], want, strict=True):
        assert g.shape == w.shape
        # the same formulas summed in another order: rounding, amplified by the
        # random blocks' conditioning
        np.testing.assert_allclose(g, w, rtol=1e-8, atol=1e-10)
    _, d_b, d_a, d0_a, lm, _, _, x, ls, _ = got
    d, rows_b, rows_a, b_idx, a_idx, h0, h1, blk, n_, ha, on_rows = case
    g, dd = _dense_gain(d, b_idx, a_idx, h0, h1, blk, n_, ha, on_rows)
    dd = dd[np.concatenate([rows_b, rows_a])]
    np.testing.assert_allclose(kern.dense_row_variance(lm, ls, d_b, d_a, d0_a, x),
                               np.einsum("ij,ji->i", dd, np.linalg.solve(g, dd.T)),
                               rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize(("k", "n", "na", "k0"), [(4, 5, 2, 0), (12, 40, 6, 6), (0, 5, 2, 2)])
def test_structured_solve_is_the_dense_gains_solve(k: int, n: int, na: int, k0: int) -> None:
    case = _case(k, n, na, k0, seed=3)
    d, _, _, b_idx, a_idx, h0, h1, blk, n_, ha, on_rows = case
    inv, _, _, _, lm, kb, g_ab, x, ls, _ = kern.structured_factor(*case)
    g, _ = _dense_gain(d, b_idx, a_idx, h0, h1, blk, n_, ha, on_rows)
    order = np.concatenate([b_idx, a_idx])  # the gain's (b, a) coordinates in the state
    full = np.zeros_like(g)
    full[np.ix_(order, order)] = g
    rhs = np.random.default_rng(7).standard_normal(len(order))
    out = np.empty_like(rhs)
    kern.structured_solve(rhs, b_idx, a_idx, inv, kb, lm, g_ab, x, ls, out)
    np.testing.assert_allclose(out, np.linalg.solve(full, rhs), rtol=1e-8, atol=1e-10)


def test_a_block_that_is_not_positive_definite_is_reported() -> None:
    d, rows_b, rows_a, b_idx, a_idx, h0, h1, blk, n, ha, on_rows = _case(3, 4, 2)
    h1[:2] = h0[:2]  # the first load's two rows alike: its 2 x 2 block is singular
    assert kern.structured_factor(d, rows_b, rows_a, b_idx, a_idx, h0, h1, blk, n, ha,
                                  on_rows)[-1] == -1.0


def test_node_covariance_is_the_numpy_formulas() -> None:
    rng = np.random.default_rng(1)
    nn, k, na = 7, 4, 3
    r = rng.standard_normal((2 * nn, k + na))
    tv_a = rng.standard_normal((2 * nn, na))
    m = rng.standard_normal((na, na))
    ls = np.linalg.cholesky(m @ m.T + na * np.eye(na))
    sq_inv = rng.standard_normal((3 * nn, 3))
    crr, cii, cri = np.empty(nn), np.empty(nn), np.empty(nn)
    kern.node_covariance(r, k, tv_a, ls, sq_inv, crr, cii, cri)
    y = sla.solve_triangular(ls, (r[:, k:] - tv_a).T, lower=True)
    a2, b2, ab = sq_inv[:nn], sq_inv[nn:2 * nn], sq_inv[2 * nn:]
    wr, wi = r[:nn, :k], r[nn:, :k]
    yr, yi = y[:, :nn], y[:, nn:]
    np.testing.assert_allclose(crr, a2[:, 0] + 2 * ab[:, 2] + b2[:, 1]
                               - (wr ** 2).sum(1) + (yr ** 2).sum(0), rtol=1e-12)
    np.testing.assert_allclose(cii, b2[:, 0] - 2 * ab[:, 2] + a2[:, 1]
                               - (wi ** 2).sum(1) + (yi ** 2).sum(0), rtol=1e-12)
    np.testing.assert_allclose(cri, -ab[:, 0] + a2[:, 2] - b2[:, 2] + ab[:, 1]
                               - (wr * wi).sum(1) + (yr * yi).sum(0), rtol=1e-12)


def test_block_row_variance_is_the_numpy_formulas() -> None:
    case = _case(4, 5, 2)
    _, _, _, _, a_idx, h0, h1, blk, n, _, on_rows = case
    inv, _, _, _, lm, kb, _, _, ls, _ = kern.structured_factor(*case)
    kt = sla.solve_triangular(lm, kb, lower=True)
    rows = len(on_rows) + 3  # three block rows without a power entry
    hbx = np.random.default_rng(2).standard_normal((rows, len(a_idx)))
    out = np.zeros(rows)
    kern.block_row_variance(h0, h1, blk, on_rows, inv, kt, hbx, ls, out)
    b = blk
    own = h0 ** 2 * inv[b, 0] + 2 * h0 * h1 * inv[b, 1] + h1 ** 2 * inv[b, 2]
    wood = ((kt[:, b] * h0 + kt[:, n + b] * h1) ** 2).sum(0)
    want = np.zeros(rows)
    want[on_rows] = own - wood
    want += (sla.solve_triangular(ls, hbx.T, lower=True) ** 2).sum(0)
    np.testing.assert_allclose(out, want, rtol=1e-10, atol=1e-12)


def test_anderson_mixing_is_the_numpy_formula() -> None:
    from itertools import pairwise

    rng = np.random.default_rng(4)
    n, memory = 12, 3
    xh, fh = np.empty((memory + 1, n)), np.empty((memory + 1, n))
    count = 0
    xs: list[np.ndarray] = []
    fs: list[np.ndarray] = []
    x = rng.standard_normal(n)
    for k in range(7):  # past the memory: the oldest go first
        dx = rng.standard_normal(n) * 0.5 ** k
        want = x + dx
        xs.append(x.copy())
        fs.append(dx.copy())
        if len(xs) > memory + 1:
            del xs[0], fs[0]
        if len(xs) > 1:
            df = np.stack([b - a for a, b in pairwise(fs)], axis=1)
            dxs = np.stack([b - a for a, b in pairwise(xs)], axis=1)
            want = x + dx - (dxs + df) @ np.linalg.lstsq(df, dx, rcond=None)[0]
        got = x.copy()
        count = kern._anderson_mix(got, dx, xh, fh, count)
        assert count == len(xs)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
        x = got


@pytest.mark.parametrize(("k", "m"), [(1, 1), (5, 1), (44, 18), (30, 178)])
def test_cho_solve_is_the_cholesky_solve(k: int, m: int) -> None:
    rng = np.random.default_rng(k + m)
    a = rng.standard_normal((k, 3 * k))
    g = np.eye(k) + a @ a.T
    b = rng.standard_normal((k, m))
    lm = np.linalg.cholesky(g)
    np.testing.assert_allclose(kern._cho_solve(lm, b), sla.cho_solve((lm, True), b),
                               rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(kern._lower_t_solve(lm, b),
                               sla.solve_triangular(lm, b, lower=True, trans="T"),
                               rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("columns", [1, 3, 8])
def test_least_squares_is_lstsq(columns: int) -> None:
    rng = np.random.default_rng(columns)
    a, b = rng.standard_normal((196, columns)), rng.standard_normal(196)
    np.testing.assert_allclose(kern._least_squares(a.T.copy(), b),
                               np.linalg.lstsq(a, b, rcond=None)[0], rtol=1e-10, atol=1e-12)


def test_least_squares_drops_a_dependent_column() -> None:
    rng = np.random.default_rng(5)
    a = rng.standard_normal((50, 3))
    a = np.column_stack([a, a[:, 0] - 2 * a[:, 2]])
    b = rng.standard_normal(50)
    g = kern._least_squares(a.T.copy(), b)
    assert g[3] == 0.0
    want = np.linalg.lstsq(a, b, rcond=None)[0]
    assert np.linalg.norm(a @ g - b) == pytest.approx(np.linalg.norm(a @ want - b), rel=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sparse_node_rows_solve_the_admittance_system(seed: int) -> None:
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    from grid.wls import lu_rows

    rng = np.random.default_rng(seed)
    n_src, n_o, nblk, m = 3, 30, 12, 5
    nn = n_src + n_o
    y = sp.random(n_o, n_o, density=0.1, random_state=seed, format="csc", dtype=complex,
                  data_rvs=lambda k: rng.standard_normal(k) + 1j * rng.standard_normal(k))
    y = (y + y.T + sp.diags(10.0 + 5j + rng.random(n_o))).tocsc()  # nonsingular
    other = rng.permutation(nn)[:n_o]
    # each block's current enters at one node, or leaves one and enters another
    inc = np.zeros((n_o, nblk))
    for j in range(nblk):
        a, b = rng.choice(n_o, 2, replace=False)
        inc[a, j] = -1.0
        if j % 2:
            inc[b, j] = 1.0
    cols = sp.csc_matrix(inc)
    w = rng.standard_normal((2 * nblk, m))
    got = kern.sparse_node_rows(*lu_rows(spla.splu(y), other), cols.indptr.astype(np.int64),
                                cols.indices.astype(np.int64), cols.data, w, nn)
    v = np.linalg.solve(y.toarray(), inc @ (w[:nblk] + 1j * w[nblk:]))
    want = np.zeros((2 * nn, m))
    want[other], want[nn + other] = v.real, v.imag
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1])
def test_ruiz_equilibration_is_the_numpy_sweeps(seed: int) -> None:
    import scipy.sparse as sp

    rng = np.random.default_rng(seed)
    n = 60
    a = sp.random(n, n, density=0.08, random_state=seed, format="csc")
    a.data *= 10.0 ** rng.uniform(-8, 8, a.nnz)  # Hachtel-like spread of magnitudes
    a = (a + a.T).tocsc()
    empty = np.flatnonzero(np.diff(a.indptr) == 0)  # columns, hence rows, without entries
    coo = a.tocoo()
    d_ref = np.ones(n)
    for _ in range(4):
        mx = np.zeros(n)
        np.maximum.at(mx, coo.row, np.abs(coo.data) * d_ref[coo.row] * d_ref[coo.col])
        mx[mx == 0] = 1.0
        d_ref /= np.sqrt(mx)
    d, data, norm = kern.ruiz_equilibrated(a.indptr, a.indices, a.data, 4)
    np.testing.assert_allclose(d, d_ref, rtol=1e-14)
    scaled = sp.csc_matrix((data, a.indices, a.indptr), shape=a.shape)
    assert norm == pytest.approx(abs(scaled).sum(axis=1).max(), rel=1e-14)
    np.testing.assert_allclose(scaled.toarray(), d_ref[:, None] * a.toarray() * d_ref[None, :],
                               rtol=1e-14)
    # the rows' largest entries: at most one, and spread over a millionth of what they were
    rows = np.flatnonzero(np.diff(sp.csr_matrix(a).indptr))
    before = abs(a).max(axis=1).toarray().ravel()[rows]
    after = abs(scaled).max(axis=1).toarray().ravel()[rows]
    assert after.max() <= 1.0 + 1e-12
    assert after.max() / after.min() < 1e-6 * before.max() / before.min()
    assert (d[empty] == 1.0).all()


def test_the_augmented_solve_refines_only_a_solve_that_is_not_backward_stable() -> None:
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    from grid.wls import _ScaledLU

    rng = np.random.default_rng(3)
    n = 80
    a = (sp.random(n, n, density=0.05, random_state=3) + sp.identity(n) * 4).tocsc()
    b = rng.standard_normal(n)
    norm = float(abs(a).sum(axis=1).max())
    exact = _ScaledLU(spla.splu(a), np.ones(n), 0, n, a, norm)
    np.testing.assert_array_equal(exact.solve(b), exact.lu.solve(b))  # nothing to refine
    # the factors of a nearby matrix: the first solve is off, refinement recovers it
    near = _ScaledLU(spla.splu((a + sp.identity(n) * 1e-3).tocsc()), np.ones(n), 0, n, a, norm)
    once = np.abs(a @ near.solve(b, refine=0) - b).max()
    twice = np.abs(a @ near.solve(b, refine=2) - b).max()
    assert once > 1e-6 and twice < 1e-3 * once


def _saddle(seed: int, n: int = 120, density: float = 0.03):
    """A sparse symmetric indefinite matrix with a zero diagonal block, as the augmented
    system has: SuperLU must pivot off the diagonal."""
    import scipy.sparse as sp

    rng = np.random.default_rng(seed)
    h = sp.random(n, n // 2, density=4 * density, random_state=seed, format="csr")
    top = sp.diags(rng.uniform(0.5, 2.0, n))
    a = sp.bmat([[top, h], [h.T, None]], format="csc")
    # the state block's diagonal as explicit zeros: the inverse is read there
    k = np.arange(n, n + n // 2)
    a = (a + sp.csc_matrix((np.zeros(k.size), (k, k)), shape=a.shape)).tocsc()
    return a


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_the_elimination_pattern_holds_superlus_factors(seed: int) -> None:
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    from grid.wls import _Elimination

    a = _saddle(seed)
    lu = spla.splu(a)
    el = _Elimination.of(lu, a)
    whole_l = sp.csc_matrix((np.ones(el.l_idx.size), el.l_idx, el.l_ptr), shape=a.shape)
    whole_u = sp.csc_matrix((np.ones(el.u_idx.size), el.u_idx, el.u_ptr), shape=a.shape)
    lower = sp.tril(lu.L, -1).tocoo()
    assert np.all(whole_l.toarray()[lower.row, lower.col] == 1)  # every entry of L in it
    upper = sp.triu(lu.U).tocoo()
    assert np.all(whole_u.toarray()[upper.row, upper.col] == 1)
    # and nothing beyond the elimination of B's pattern, done densely with booleans
    b = np.zeros(a.shape, dtype=bool)
    coo = a.tocoo()
    b[lu.perm_r[coo.row], lu.perm_c[coo.col]] = True
    for i in range(b.shape[0]):
        below, right = np.flatnonzero(b[i + 1:, i]) + i + 1, np.flatnonzero(b[i, i + 1:]) + i + 1
        b[np.ix_(below, right)] = True
    assert np.array_equal(np.tril(b, -1), whole_l.toarray() == 1)
    assert np.array_equal(np.triu(b), whole_u.toarray() == 1)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_the_selected_inverse_is_the_inverse_on_its_pattern(seed: int) -> None:
    import scipy.sparse.linalg as spla

    from grid.wls import _Elimination

    a = _saddle(seed)
    lu = spla.splu(a)
    el = _Elimination.of(lu, a)
    z = el.inverse(lu)
    assert z is not None
    inv = np.linalg.inv(a.toarray())
    n = a.shape[0]
    # every entry where A has one (the transposed positions of S), the diagonal included
    coo = a.tocoo()
    got = el.entries(z, coo.col, coo.row)
    assert got is not None
    np.testing.assert_allclose(got, inv[coo.col, coo.row], rtol=1e-9,
                               atol=1e-12 * np.abs(inv).max())
    assert np.count_nonzero(inv[np.arange(n), np.arange(n)]) > 0
    # a position off the pattern is refused, not guessed
    dense = np.abs(inv) > 0
    off = [(p, q) for p in range(n) for q in range(n)
           if dense[p, q] and el.entries(z, np.array([p]), np.array([q])) is None]
    assert off, "the test matrix's inverse is dense: some positions lie off the pattern"


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_kept_column_order_factors_to_the_bit(seed: int) -> None:
    """SuperLU given its own (structural) column order gives the same factorization,
    and the adapter keeps SuperLU's ``Pr A Pc = L U``."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    from grid.wls import _ColumnOrder

    a = _saddle(seed)
    lu = spla.splu(a)
    order = _ColumnOrder.of(lu.perm_c, a)
    other = a.copy()
    other.data = other.data * np.random.default_rng(seed).uniform(0.5, 2.0, other.nnz)
    kept = order.factor(other)
    b = np.random.default_rng(seed + 10).standard_normal((a.shape[0], 3))
    np.testing.assert_array_equal(kept.solve(b), spla.splu(other).solve(b))
    n = a.shape[0]
    pr = sp.csc_matrix((np.ones(n), (kept.perm_r, np.arange(n))))
    pc = sp.csc_matrix((np.ones(n), (np.arange(n), kept.perm_c)))
    np.testing.assert_allclose((pr @ other @ pc).toarray(), (kept.L @ kept.U).toarray(),
                               atol=1e-12)
