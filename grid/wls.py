"""Three-phase weighted-least-squares state estimation in rectangular voltages.

Pipeline: feeder -> :class:`_Network` (structure every measurement set shares) ->
:class:`WlsEstimator` (one measurement set: state reduction, row layout, Jacobian maps)
-> Gauss-Newton on one snapshot's values -> :class:`~grid.estimate.Estimate`.

**State.** The full state is ``w = [V, I]``: every node voltage in p.u. of its own base
and every load *element* current (one element per wye phase, one per delta phase pair),
p.u. of its node's current base (``S_BASE_VA`` = 1 MVA). The reported state is ``V`` in
rectangular form; ``I`` is what makes loads exact: an element's power is ``U conj(I)``
with ``U = V_i`` (wye) or ``V_i - V_j`` (delta), so a delta load's P/Q, which is no
function of one node's injection, is modelled without approximation, and several loads
on one node simply add their currents to its injection.

**Exact constraints are eliminated, not weighted.** Kirchhoff's law fixes every node
injection but the source's: a load bus injects the sum of its elements' currents
(``i = inc @ I``), a node no element touches injects nothing, a zero-injection bus
(the snapshot's ``zero_injection`` measurements) injects nothing. So the reduced state

    u = [V_source, I, j_free]      (j_free: injections of zero-injection buses whose
                                    zero-injection measurement the snapshot lacks)

determines ``V = Z_s V_source + Z (inc I + j_free)`` exactly, ``Z`` being the
(pseudo-)inverse of the admittance matrix without the source nodes. An electrically
floating part (a delta-delta secondary's zero sequence) lies in ``Z``'s null space and
is held at zero, as OpenDSS's anti-float admittance to ground holds it. Weighting zero
injections with their ``sigma_i_pu`` instead squares admittances of hundreds of p.u.
against a sigma of 3e-6 and leaves IEEE 123's gain singular to working precision; as
constraints they hold exactly (their ``sigma_i_pu`` is read but not used) and the gain
stays small and well conditioned. Gauss-Newton runs on ``u``.

**Measurement rows** (whitened: ``r = (z - h) / sigma``)::

    voltage_phasor      V_k as two rows, along the measured phasor (sigma_vm) and across
                        it (|V| sigma_va): the rectangular measurement with its exact
                        first-order correlated 2x2 covariance, rotated to diagonal form
    current_phasor      Yprim V (A) at the PMU-bus terminal, into the branch, rotated
    power               P + jQ = 1000 kW * sum of the load's element powers U conj(I)
    voltage_magnitude   |V_k|
    phase split         (structural; sigma ``structural_sigma_pu``) a load of several
                        elements shares its power as OpenDSS does: each element gets the
                        same nominal share scaled by ``|U|**k``, ``k`` the load model's
                        exponent for P and for Q (:func:`load_exponents`)

**Gauss-Newton** starts from the no-load profile (or a given voltage profile, e.g.
P2N2's) with each measured load's current set to its measured power at those voltages
and refined by two current-voltage sweeps; it stops when no node voltage moved more
than ``tolerance_pu`` (1e-8 p.u.). Once the update is below 1e-4 p.u. and contracting,
the last factorized gain is kept (chord steps: the gradient is still exact, so the
solution is the same).

**Observability** is decided at the start point, before iterating, from the first
factorization of the reduced gain: a pivot that is negligible against its own diagonal
(Jacobi-scaled, below ``pivot_tolerance``) flags the weak directions of the gain; the
nodes whose voltage those directions leave undetermined (standard deviation above 0.1
p.u.; an exact null direction gives them an astronomic one) are named in
:class:`~grid.errors.NotObservableError`. A gain that is merely ill conditioned goes on.

How weak a direction is depends on the snapshot's values (its sigmas weight the rows,
its measured powers set the start point's currents); whether a direction is *exactly*
null does not: that is decided by which quantities are measured, the layout. So each
estimator (one layout) remembers its *structural* verdict: after its first unobservable
snapshot, the gain at a generic point (that snapshot's start, perturbed) is examined for
exact null directions only (Jacobi-scaled eigenvalues below ``_EXACT_NULL`` of the
largest); where they leave nodes undetermined, every later snapshot of the layout is
answered at once with a NotObservableError naming those nodes, without factorizing.
Such an answer names the nodes no values of the layout can determine; nodes that only a
snapshot's own values would leave weakly determined are not examined again (a
structurally observable layout is still checked snapshot by snapshot, as above).

**Statistics.** ``Cov(u) = G⁻¹`` and ``Cov(V) = T_V G⁻¹ T_V^H``, wanted on its 2x2
diagonal blocks only; the residual covariance ``Omega = R - H G⁻¹ H^T`` on its diagonal
only. Both are squared row norms of ``A L^-T`` (``G = L L^T``). Rows that keep almost
none of their variance in the residual (critical measurements) have no normalized
residual. When the chi-square test fails, the measurement with the largest normalized
residual (above ``lnr_threshold``) is removed and the snapshot estimated again from
the last solution, up to ``max_bad_data`` times.

**The gain.** The reduced gain is dense (IEEE 123 in scenario 1: 196 x 196, every entry
non-zero): forming and factorizing it three or four times a snapshot, and the node
covariances from it, was most of a snapshot's time. By default (``gain="structured"``)
Gauss-Newton keeps its exact gradient but solves with :class:`_StructuredGain`: the dense
rows (phasors, magnitudes, phase splits) exactly, each power row's dependence on its own
load's current and on the few other coordinates exactly, without a load row's
dependence on the other loads' currents (a load current times a feeder impedance): a
2 x 2 block per load plus a low-rank part, inverted by Woodbury and a small Schur
complement, with its small loops compiled (:mod:`grid._wls_kernels`). The fixed point is
the same WLS estimate; node sigmas and normalized residuals come from that gain (within
1e-3 of the exact gain's on IEEE 123). Where it does not apply (no load block, or most
of the state outside the blocks) or its first factorization leaves any doubt about
observability, the exact gain decides. ``gain="exact"``: the dense gain, by LAPACK's
Cholesky or (``factorization="sparse"``) SuperLU in an ordering computed once per
measurement set; both decide observability from the same scaled pivots.

Performance note: the dense kernels are small; multi-threaded BLAS on a busy machine
makes them far slower than one thread. Run estimators with BLAS limited to one thread
(``threadpoolctl`` or ``OPENBLAS_NUM_THREADS=1``); ``dsse estimate`` and ``dsse bench``
do.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import threading
import time
import warnings
import weakref
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from itertools import chain, pairwise
from typing import Any, Protocol

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse.csgraph import connected_components
from scipy.stats import chi2

from grid import _wls_kernels
from grid.errors import ConvergenceError, InvalidMeasurement, NotObservableError
from grid.estimate import Estimate, WlsDiagnostics
from grid.feeder import S_BASE_VA, Feeder, FeederState, Load
from grid.measurements import (
    CHANNELS,
    DISCRETE_KINDS,
    SIGMA_KEYS,
    LayoutKey,
    MeasurementBlock,
    MeasurementLayout,
    feeder_state,
    layout_key_of,
)
from grid.util import OwnerCache

KW_PER_PU = S_BASE_VA / 1e3  # 1 p.u. of power is 1000 kW
LOAD_EXPONENTS: dict[int, tuple[float, float]] = {
    1: (0, 0), 2: (2, 2), 3: (0, 2), 5: (1, 1), 6: (0, 0), 7: (0, 2)}
"""(P, Q) exponents of the voltage dependence of each OpenDSS load model inside its
voltage band. Model 4 (CVR) has its load's own (:func:`load_exponents`). Model 8 (ZIP)
needs coefficients feeder.json does not keep: its elements get no phase-split rows."""


def load_exponents(load: Load) -> tuple[float, float] | None:
    """The (P, Q) exponents of ``|V|`` in a load's power inside its voltage band.

    None for a model whose dependence is not a power of ``|V|`` (ZIP).
    """
    if load.model == 4:
        return (load.cvr_watts, load.cvr_vars)
    return LOAD_EXPONENTS.get(load.model)


FACTORIZATIONS = ("auto", "dense", "sparse")
FORMULATIONS = ("auto", "reduced", "sparse")
GAINS = ("structured", "exact")
_PHASE_DEG = {"a": 0.0, "b": -120.0, "c": 120.0}
_CACHE_SIZE = 64
_RANK_TOL = 1e-9
_DENSE_MAX = 4000  # "auto": reduced states up to this size are factorized densely
# "auto": feeders up to this many nodes use the dense reduced state, larger ones the
# sparse constrained formulation (SparseWlsEstimator): the reduction needs the dense
# inverse of the admittance matrix, cubic in the node count
_DENSE_NODES = 1500
# the anti-float admittance to ground at every node, relative to an ordinary node's
# (Network._y_oo): 1e-9 left the European LV feeder's flat start 2e-4 p.u. from its
# no-load profile, this 1e-6
_ANTI_FLOAT = 1e-12
_STIFF_PU = 1e4  # "auto": a series element above this admittance (p.u.) asks for "sparse"
# sigma of a Kirchhoff row that a stiff element enters, in the augmented system, relative
# to the row's ordinary (not stiff) admittances: see SparseWlsEstimator._stiff_rotation
# (the other rows hold exactly: SparseWlsEstimator._pattern)
_KIRCHHOFF_SIGMA = 1e-8
# the sparse formulation's node standard deviations come from a dense basis of Kirchhoff's
# law, (nodes + elements) x (free coordinates) real entries, up to this many (32 MB);
# beyond, from the selected inverse of the exact-constraint augmented matrix. The European
# LV feeder's basis has 0.64 million, EPRI ckt5's 27 million, IEEE 8500's 103 million.
_SPARSE_BASIS_MAX_ENTRIES = 4_000_000
# without a sparse LU of the constrained nodes' admittance the basis is an SVD of the
# constraints, cubic: only up to this many nodes
_SPARSE_SVD_MAX_NODES = 1000
# the sparse formulation's updates stall at its solve's round-off floor (IEEE 37: 1-3e-8
# p.u. against the 1e-8 tolerance); updates that stop shrinking within this many
# tolerances of zero end the iteration
_STALL_TOLERANCES = 100.0
_REFINE_BACKWARD = 1e-15  # normwise backward error (about 4.5 eps) that ends refinement
_AUG_PIVOT_TOL = 1e-18  # a smaller pivot of the equilibrated augmented LU: examine it
# The augmented matrices are factored with SuperLU's own panel size and supernode
# relaxation. One column a panel without relaxed supernodes was faster (IEEE 8500: 41
# against 59 ms a factorization) but once crashed the process on an exactly singular
# matrix (an unobservable switch state, in a fresh-clone test run): a known SuperLU
# fault, an uninitialised column structure read while pivoting (xiaoyeli/superlu#33).
# Once the update is this small the gain is kept (chord steps). The gradient is still
# recomputed every iteration, so the fixed point is the same; near the solution Gauss-
# Newton's steps shrink about quadratically, so the kept gain (used for the covariances
# too) is that of a point within the next, much smaller, step of the solution.
_CHORD_STEP_PU = 1e-4
# The sparse formulation keeps its factor while each step shrinks at least this much: a
# new SuperLU factorization costs some five chord steps there, and on stiff feeders Gauss-
# Newton itself converges linearly near the answer (the IEEE 123 field feeder: 8.7e-5,
# then 1.2e-5 on the kept factor, 1.2e-5 again on a new one), so a new factor seldom buys
# a step. 0.05 cost the field feeder 19.5 ms a known-state snapshot, 0.25 14.3 ms
# (European LV: 422 and 295 ms); the answer is the same (chord steps take the current
# gradient). Below _STALL_TOLERANCES tolerances the factor is kept however slowly the steps
# shrink: with Kirchhoff's law exact a fresh factor's step is good only to the augmented
# solve's round-off (IEEE 37: some 3e-6 p.u. along its zero-sequence direction), and a
# snapshot there wandered for 30 iterations on new factors where the kept one converged.
_SPARSE_CHORD_CONTRACTION = 0.25
# the structured gain is kept once the update is below this (its rate is its own: what it
# leaves out, not how far its point is from the answer)
_STRUCTURED_KEEP_PU = 1e-3
_ANDERSON_MEMORY = 8  # updates the kept-gain iteration of the structured gain mixes
_START_SWEEPS = 2  # current-voltage sweeps of the start (a rough power flow)
_DIVERGED_PU = 10.0  # a node voltage update this large: Gauss-Newton diverged
_UNOBSERVABLE_SIGMA_PU = 0.1  # a node whose sigma would exceed this cannot be estimated
# A Jacobi-scaled gain eigenvalue below this share of the largest is an exact null
# direction: those sit at round-off (~1e-16), while directions the measurements see only
# weakly (IEEE 123 without loads S28a and S29a: ~3e-12) are value-dependent.
_EXACT_NULL = 1e-14
_PQ_ROT = np.array([1.0, -1j])  # Re(rot * x) is x's real part, then its imaginary part


@dataclass(frozen=True)
class WlsOptions:
    """Settings of the WLS estimator.

    Attributes:
        max_iterations: Gauss-Newton iteration limit.
        tolerance_pu: convergence when the largest node-voltage update is below this (p.u.).
        chi2_confidence: confidence of the chi-square test of the objective.
        bad_data: when the test fails, remove the measurement with the largest
            normalized residual and estimate again, up to ``max_bad_data`` times.
        max_bad_data: at most this many measurements are removed.
        lnr_threshold: a measurement is removed only if its normalized residual exceeds this.
        structural_sigma_pu: sigma of the phase-split rows (p.u. power).
        pivot_tolerance: a Jacobi-scaled pivot below this makes the start point's gain
            suspect: its weak directions are examined, and the snapshot is unobservable
            where they leave a node's voltage undetermined (sigma above 0.1 p.u.).
        omega_min: rows that keep less than this share of their variance in the residual
            (critical measurements, the exact phase-split rows) have no normalized
            residual: a gross error there barely shows in the residual.
        covariance: compute standard deviations and normalized residuals (without them
            there is no bad-data removal either).
        factorization: ``dense`` (LAPACK Cholesky), ``sparse`` (SuperLU) or ``auto``
            (of the reduced gain).
        formulation: ``reduced`` (dense reduced state), ``sparse`` (full state with
            Kirchhoff's law as constraints, :class:`SparseWlsEstimator`) or ``auto``
            (reduced up to 1,500 nodes without regulators or stiff series elements,
            sparse otherwise).
        gain: the reduced formulation's Gauss-Newton gain: ``structured`` (a block
            diagonal part per load plus the dense measurement rows, inverted in small
            pieces; the gradient stays exact, so the estimate is the same) or ``exact``
            (the dense gain, factorized as ``factorization`` says). ``structured``
            falls back to ``exact`` where it does not apply or observability is in
            doubt.
    """

    max_iterations: int = 30
    tolerance_pu: float = 1e-8
    chi2_confidence: float = 0.99
    bad_data: bool = True
    max_bad_data: int = 5
    lnr_threshold: float = 3.0
    structural_sigma_pu: float = 1e-6
    pivot_tolerance: float = 1e-8
    omega_min: float = 1e-4
    covariance: bool = True
    factorization: str = "auto"
    formulation: str = "auto"
    gain: str = "structured"

    def __post_init__(self) -> None:
        if self.factorization not in FACTORIZATIONS:
            raise ValueError(f"factorization must be one of {', '.join(FACTORIZATIONS)}")
        if self.formulation not in FORMULATIONS:
            raise ValueError(f"formulation must be one of {', '.join(FORMULATIONS)}")
        if self.gain not in GAINS:
            raise ValueError(f"gain must be one of {', '.join(GAINS)}")
        if self.max_iterations < 1 or self.tolerance_pu <= 0:
            raise ValueError("max_iterations must be >= 1 and tolerance_pu > 0")


class MeasurementLike(Protocol):
    """What the estimator reads of a measurement's place (Measurement, PlannedMeasurement)."""

    id: str
    kind: str
    bus: str
    phase: str | None
    element: str | None


# --- the feeder's structure ---------------------------------------------------------------


class _Network:
    """What every measurement set on one feeder shares.

    Attributes:
        n: number of nodes.
        ne: number of load elements.
        el_from, el_to: the element's node and its other node (-1: ground).
        load_elements: the element indices of each load.
        inc: node-element incidence, node injections ``i = inc @ I`` (n x ne).
        d_el: element voltages ``U = d_el @ V`` (ne x n).
        src, other: source nodes and all the others.
        z_oo: pseudo-inverse of the admittance matrix without the source nodes (dense).
        z_os: the no-load response of the other nodes to the source voltages (dense).
        floating_nodes: nodes with an electrically floating component.
        v_flat: the no-load voltage profile, the flat start.
    """

    def __init__(self, feeder: Feeder, state: FeederState | None = None) -> None:
        self.feeder = feeder
        self.state = state or feeder.default_state
        n = feeder.n_nodes
        self.n = n
        y = feeder.ybus_pu_at(self.state).tocsr()
        y.sum_duplicates()
        self.y = y
        el_from: list[int] = []
        el_to: list[int] = []
        self.load_elements: list[list[int]] = []
        for ld in feeder.loads:
            elems = []
            for a, b in ld.terminals:
                elems.append(len(el_from))
                el_from.append(a)
                el_to.append(-1 if b is None else b)
            self.load_elements.append(elems)
        ne = len(el_from)
        self.ne = ne
        self.el_from = np.asarray(el_from, dtype=int)
        self.el_to = np.asarray(el_to, dtype=int)
        inc_r = el_from + [b for b in el_to if b >= 0]
        inc_c = list(range(ne)) + [e for e, b in enumerate(el_to) if b >= 0]
        inc_v = [-1.0] * ne + [1.0] * (len(inc_r) - ne)
        self.inc = sp.csr_matrix((inc_v, (inc_r, inc_c)), shape=(n, ne))
        self.d_el = sp.csr_matrix((-np.asarray(inc_v), (inc_c, inc_r)), shape=(ne, n))
        self.src = np.asarray(feeder.source_nodes, dtype=int)
        is_src = np.zeros(n, dtype=bool)
        is_src[self.src] = True
        self.other = np.flatnonzero(~is_src)
        self.v_source = np.array([np.exp(1j * math.radians(_PHASE_DEG[feeder.node_phase[i]]))
                                  for i in self.src])

    @cached_property
    def split_pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The phase-split rows' element pairs and their (P, Q) exponents.

        Consecutive elements of every load of several elements whose model has known
        exponents; the same for every measurement set of the feeder.
        """
        split_a: list[int] = []
        split_b: list[int] = []
        split_k: list[tuple[int, int]] = []
        for k, ld in enumerate(self.feeder.loads):
            elems = self.load_elements[k]
            k_pq = load_exponents(ld)
            if len(elems) > 1 and k_pq is not None:
                for a, b in pairwise(elems):
                    split_a.append(a)
                    split_b.append(b)
                    split_k.append(k_pq)
        return (np.asarray(split_a, dtype=int), np.asarray(split_b, dtype=int),
                np.asarray(split_k, dtype=float).reshape(-1, 2))

    @cached_property
    def _dense_impedance(self) -> tuple[np.ndarray, np.ndarray, list[int]]:
        return self._impedance()

    @property
    def z_oo(self) -> np.ndarray:
        """Pseudo-inverse of the admittance matrix without the source nodes (dense)."""
        return self._dense_impedance[0]

    @property
    def z_os(self) -> np.ndarray:
        """No-load response of the other nodes to the source voltages (dense)."""
        return self._dense_impedance[1]

    @property
    def floating_nodes(self) -> list[int]:
        """Nodes with an electrically floating component."""
        return self._dense_impedance[2]

    def _y_oo(self) -> sp.csc_matrix:
        """The admittance matrix without the source nodes.

        A tiny anti-float admittance to ground sits on its diagonal, as OpenDSS keeps a
        floating part at zero: ``_ANTI_FLOAT`` of an ordinary node's admittance (the
        median diagonal) at every node. Not of each node's own: 1e-9 of that gave a
        stiff element's nodes (a switch of 3e10 p.u. on EPRI ckt24) a shunt of tens of
        p.u. (210 p.u. in all on ckt24), and the no-load profile (the flat start) was 0.50
        p.u. from OpenDSS's there (ckt5 0.62).
        """
        o = self.other
        y_oo = self.y[o][:, o].tocsc()
        d = np.abs(y_oo.diagonal())
        ordinary = float(np.median(d[d > 0])) if (d > 0).any() else 1.0
        return (y_oo + sp.identity(len(o), format="csc") * (_ANTI_FLOAT * ordinary)).tocsc()

    @cached_property
    def y_oo_lu(self) -> Any:
        """Sparse LU of the admittance matrix without the source nodes (``_y_oo``).

        Ordered by minimum degree on its (symmetric) pattern with diagonal pivots: a
        radial feeder's factors then have no fill-in (IEEE 123: 2,074 nonzeros against
        3,323 in SuperLU's default column ordering), and a solve costs what they hold.
        """
        return spla.splu(self._y_oo(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                         options={"SymmetricMode": True})

    @cached_property
    def y_oo_rows(self) -> tuple[np.ndarray, ...]:
        """``y_oo_lu`` for :func:`grid._wls_kernels.sparse_node_rows` (see :func:`lu_rows`)."""
        return lu_rows(self.y_oo_lu, self.other)

    @cached_property
    def v_flat(self) -> np.ndarray:
        """The no-load voltage profile, the flat start."""
        flat = np.zeros(self.n, dtype=complex)
        flat[self.src] = self.v_source
        if "_dense_impedance" in self.__dict__:  # the reduced state's inverse is at hand
            flat[self.other] = self.z_os @ self.v_source
        else:
            rhs = -(self.y[self.other][:, self.src] @ self.v_source)
            flat[self.other] = self.y_oo_lu.solve(rhs)
        return flat

    def _impedance(self) -> tuple[np.ndarray, np.ndarray, list[int]]:
        """Pseudo-inverse of the admittance matrix without the source, by a dense SVD.

        Done once per feeder and state (cubic in the node count). A null space is an
        electrically floating part; the pseudo-inverse gives it no voltage.
        """
        yd = self.y.toarray()
        o, s_ = self.other, self.src
        y_oo = yd[np.ix_(o, o)]
        u, sv, vh = np.linalg.svd(y_oo)
        keep = sv > _RANK_TOL * sv[0]
        z_oo = (vh[keep].conj().T / sv[keep]) @ u[:, keep].conj().T
        z_os = -z_oo @ yd[np.ix_(o, s_)]
        floating = sorted({int(o[j]) for vec in vh[~keep]
                           for j in np.flatnonzero(np.abs(vec) > 1e-9)})
        return z_oo, z_os, floating


_NETWORKS: weakref.WeakKeyDictionary[Feeder, dict[FeederState, _Network]] = \
    weakref.WeakKeyDictionary()
_LOCK = threading.RLock()  # the network cache is shared by the service's worker threads
_NETWORKS_PER_FEEDER = 16
_STDOUT_LOCK = threading.Lock()


@contextlib.contextmanager
def _c_stdout_to_stderr() -> Any:
    """C-level writes to stdout go to stderr meanwhile.

    SuperLU's BLAS reports an exactly singular pivot (an unobservable snapshot) with
    ``** On entry to DTRSV parameter number 6 had an illegal value`` on the process's
    stdout, which corrupted the JSON that ``dsse evaluate`` and ``dsse estimate`` print
    there; the error itself is raised as ``NotObservableError``.
    """
    fd, err = 1, 2  # the C library writes to the process's descriptor 1, whatever sys.stdout is
    with _STDOUT_LOCK:
        with contextlib.suppress(AttributeError, OSError, ValueError):
            sys.stdout.flush()
        saved = -1
        try:
            saved = os.dup(fd)
            os.dup2(err, fd)
        except OSError:  # no descriptor 1 or 2 (a daemon): nothing to keep clean
            if saved >= 0:
                os.close(saved)
            saved = -1
        try:
            yield
        finally:
            if saved >= 0:
                os.dup2(saved, fd)
                os.close(saved)


def _network(feeder: Feeder, state: FeederState | None = None) -> _Network:
    st = state or feeder.default_state
    with _LOCK:
        nets = _NETWORKS.setdefault(feeder, {})
        net = nets.get(st)
        if net is None:
            net = _Network(feeder, st)
            if len(nets) >= _NETWORKS_PER_FEEDER:
                nets.pop(next(iter(nets)))
            nets[st] = net
        return net


def lu_rows(lu: Any, other: np.ndarray) -> tuple[np.ndarray, ...]:
    """A SuperLU factorization as :func:`grid._wls_kernels.sparse_node_rows` takes it.

    Args:
        lu: ``scipy.sparse.linalg.splu`` of a complex matrix over the nodes ``other``.
        other: the node of each of its rows.

    Returns:
        The rows of ``L`` and ``U`` (index pointers, columns, real and imaginary parts),
        the row and column permutations, and ``other``, all contiguous.
    """
    out: list[np.ndarray] = []
    for factor in (lu.L, lu.U):
        rows = factor.tocsr()
        rows.sort_indices()
        out += [rows.indptr.astype(np.int64), rows.indices.astype(np.int64),
                np.ascontiguousarray(rows.data.real), np.ascontiguousarray(rows.data.imag)]
    return (*out, lu.perm_r.astype(np.int64), lu.perm_c.astype(np.int64),
            np.asarray(other, dtype=np.int64))


def _real_rows(a: np.ndarray) -> np.ndarray:
    """Real-form rows of complex-linear rows ``a``.

    Row ``2k`` is the real part of ``a_k u``, row ``2k + 1`` its imaginary part, against
    the real state ``x``, which interleaves ``Re u_j, Im u_j`` (so that ``x`` viewed as
    complex is ``u``): the coefficients of ``(Re u_j, Im u_j)`` are ``(Re a, -Im a)``
    and ``(Im a, Re a)``, the float views of ``conj(a)`` and ``1j conj(a)``.
    """
    out = np.empty((2 * a.shape[0], 2 * a.shape[1]))
    ca = np.conj(a)
    out[0::2] = ca.view(np.float64)
    out[1::2] = (1j * ca).view(np.float64)
    return out


# --- factorizations of the reduced gain ----------------------------------------------------


class _DenseCholesky:
    """LAPACK Cholesky of the dense gain."""

    def __init__(self, g: np.ndarray) -> None:
        self.d = np.diagonal(g).copy()
        c, info = sla.lapack.dpotrf(g, lower=1, clean=1)
        if info != 0:
            raise np.linalg.LinAlgError(f"gain not positive definite (pivot {info})")
        self.c = c
        self._linv32: np.ndarray | None = None

    def scaled_pivots(self) -> np.ndarray:
        """Each pivot over its own diagonal entry: 1 alone, ~0 where dependent."""
        return np.diagonal(self.c) ** 2 / self.d

    def solve(self, b: np.ndarray) -> np.ndarray:
        """``G^-1 b``."""
        return sla.lapack.dpotrs(self.c, b, lower=1)[0]

    def covariance_rows(self, a: np.ndarray) -> np.ndarray:
        """``A L^-T``, whose squared row norms are ``diag(A G^-1 A^T)``.

        ``L^-1`` is computed in double precision, the product in single precision (``a``
        is float32): ample for standard deviations and residual variances above
        ``omega_min``, and twice as fast.
        """
        if self._linv32 is None:
            linv, info = sla.lapack.dtrtri(self.c, lower=1)
            if info != 0:
                raise np.linalg.LinAlgError("singular Cholesky factor")
            self._linv32 = linv.astype(np.float32)
        return sla.blas.strmm(1.0, self._linv32, a, side=1, lower=1, trans_a=1)


class _SparseLU:
    """SuperLU of the gain in a fixed symmetric fill-reducing order, without pivoting."""

    def __init__(self, g: np.ndarray, perm: np.ndarray) -> None:
        gp = sp.csc_matrix(g[np.ix_(perm, perm)])
        self.d = np.diagonal(g)[perm]
        self.perm = perm
        self.lu = spla.splu(gp, permc_spec="NATURAL", diag_pivot_thresh=0.0,
                            options={"SymmetricMode": True})
        self._s: np.ndarray | None = None

    def scaled_pivots(self) -> np.ndarray:
        """Each pivot over its own diagonal entry: 1 alone, ~0 where dependent."""
        return self.lu.U.diagonal() / self.d

    def solve(self, b: np.ndarray) -> np.ndarray:
        """``G^-1 b``."""
        out = np.empty_like(b)
        out[self.perm] = self.lu.solve(np.ascontiguousarray(b[self.perm]))
        return out

    def covariance_rows(self, a: np.ndarray) -> np.ndarray:
        """``A S`` with ``S S^T = G^-1``: its squared row norms are ``diag(A G^-1 A^T)``."""
        if self._s is None:
            cov = self.solve(np.eye(len(self.perm)))
            self._s = np.linalg.cholesky((cov + cov.T) / 2)
        return a @ self._s.astype(a.dtype)


Factor = _DenseCholesky | _SparseLU


# --- the structured chord gain ------------------------------------------------------------


@dataclass
class _Partition:
    """How one set of active rows splits the reduced state for :class:`_StructuredGain`.

    ``b``: the currents of the single-element loads with an active power measurement, a
    2 x 2 block each (its real and imaginary part); ``a``: the rest (source voltages,
    free injections, the currents of other loads).
    """

    b_idx: np.ndarray  # real state indices of the b coordinates (every Re part, then every Im)
    a_idx: np.ndarray  # real state indices of the a coordinates (pairs: Re, Im)
    a_cplx: np.ndarray  # complex columns of u holding the a coordinates
    blk_rows: np.ndarray  # the block rows: active power rows (positions among nonlinear rows)
    row_blk: np.ndarray  # each block row's b block, or -1
    ent_keep: np.ndarray  # the entries on block rows
    ent_pos: np.ndarray  # each kept entry's position in blk_rows
    ent_on_b: np.ndarray  # kept entries whose element is a b block (a mask)
    ent_a_col: np.ndarray  # per kept entry: a-local complex column of its element, or -1
    keep_el: np.ndarray  # the kept entries' elements
    own_col: np.ndarray  # ... and where their elements' currents sit in u
    nblk: int  # b blocks
    on_rows: np.ndarray  # block rows that have a b block
    blk_of: np.ndarray  # ... and its block
    n_nodes: int
    tv_sq: np.ndarray  # (3 nodes, nblk): a^2, b^2, ab of the node rows over b (float32)
    tv_a: np.ndarray  # node-voltage rows (every Re row, then every Im) over a
    # where the b blocks' currents enter Y_oo (index pointers, positions, incidence)
    b_inc: tuple[np.ndarray, np.ndarray, np.ndarray]
    y_rows: tuple[np.ndarray, ...]  # the network's _Network.y_oo_rows
    rows_b: np.ndarray  # the dense rows with entries over b
    rows_a: np.ndarray  # ... and those over a alone (a PMU at the source)
    dense_pos: np.ndarray  # each of rows_b, then rows_a: its place among all rows (-1: none)
    blk_pos: np.ndarray  # each block row's place among all rows

    @cached_property
    def arrays(self) -> tuple[Any, ...]:
        """The arrays the compiled kernels take, in their order.

        As :func:`grid._wls_kernels.structured_iterations` and ``structured_estimate``
        unpack them.
        """
        return (self.ent_keep, self.ent_pos, self.own_col, self.ent_on_b, self.ent_a_col,
                self.keep_el, self.a_cplx, self.on_rows, self.blk_of, self.rows_b,
                self.rows_a, self.b_idx, self.a_idx, self.blk_pos, self.dense_pos,
                self.tv_sq, self.tv_a, self.y_rows, self.b_inc)


class _StructuredGain:
    """A Gauss-Newton gain with the feeder's structure, factorized in small pieces.

    The reduced gain is dense because every load's power depends on every current
    through the element voltages (``conj(I) dU``); in a pseudo-measured load's row
    those couplings are a small share (a load current times a feeder impedance). This
    gain keeps the dense rows (phasors, magnitudes, the near-exact phase splits) exactly,
    and every power row's dependence on its own load's current and on the few ``a``
    coordinates, and drops a power row's dependence on the *other* single-element loads'
    currents. What is left over the ``b`` coordinates is block diagonal ``B`` (2 x 2 a
    load) plus the k dense rows ``D``::

        G = [[B + D_b^T D_b, G_ba], [G_ab, G_aa]]

    ``(B + D_b^T D_b)^-1 = B^-1 - K^T K`` (Woodbury: ``K = L_M^-1 D_b B^-1`` with
    ``L_M L_M^T = I + D_b B^-1 D_b^T``, k x k) and the ``a`` part is solved through its
    Schur complement ``S``. Solves apply ``K^T K`` as ``kb^T M^-1 kb`` (``kb = D_b B^-1``)
    and only the statistics form ``K``. A factorization costs O(n k^2) and a solve
    O(n k), where the dense gain costs O(n^3) and O(n^2).

    It is Gauss-Newton's chord gain: the gradient stays exact, so the iteration
    converges to the same WLS estimate, and the dropped couplings show only in the rate
    and in the covariances taken from it (relative differences below 1e-3 on IEEE 123).

    Raises:
        numpy.linalg.LinAlgError: a block or a Schur complement is not positive
            definite (the caller then lets the exact gain decide).
    """

    def __init__(self, part: _Partition, pieces: tuple[Any, ...]) -> None:
        """The gain from :func:`grid._wls_kernels.structured_gain`'s pieces."""
        self.part = part
        (self.d, self.ha, self.h0, self.h1, self.inv, self.d_b, self.d_a, self.d0_a, self.lm,
         self.kb, self.g_ab, self.x, self.ls, min_pivot) = pieces
        if min_pivot < 0:
            raise np.linalg.LinAlgError("a load's power rows do not determine its current")
        self.min_pivot = float(min_pivot)

    def statistics(self, v: np.ndarray, r: np.ndarray, weight: np.ndarray,
                   row_meas: np.ndarray, omega_min: float
                   ) -> tuple[np.ndarray, np.ndarray, float | None, int]:
        """Node sigmas and the largest normalized residual, in one compiled call.

        Node voltages are complex-linear in the state (``V = T u``), so over a b block
        the Re and Im rows are ``[a, b]`` and ``[-b, a]`` with ``a, b`` fixed by the
        layout: their ``B^-1`` part needs only the layout's ``a^2, b^2, ab`` (in single
        precision: the PMUs' information is a small share of a node's prior variance, so
        nothing is lost to cancellation). The Woodbury and Schur parts need the node rows
        over b times ``[K^T, X]``: a solve with the sparse LU of ``Y_oo``
        (:func:`~grid._wls_kernels.sparse_node_rows`), whose cost grows with the factors'
        nonzeros where the product with the dense node-by-load rows grew with the nodes
        times the loads (0.20 against 1.06 ms on the 363-node feeder of ``dsse bench
        --only pgm``). A row's variance in the residual is ``1 - diag(H G^-1 H^T)``: for
        the dense rows its Woodbury part is ``diag(I - M^-1)`` (``D_b B^-1 D_b^T = M - I``).

        Args:
            v: the estimated node voltages.
            r: the whitened residuals of every row.
            weight: every row's weight (0: removed).
            row_meas: every row's measurement (-1: none).
            omega_min: rows keeping less of their variance have no normalized residual.

        Returns:
            ``(sigma_vm_pu, sigma_va_deg, lnr, lnr_row)``; ``lnr`` None and ``lnr_row``
            -1 where no row has a normalized residual.
        """
        part = self.part
        svm, sva, lnr, row = _wls_kernels.structured_statistics(
            v, part.y_rows, part.b_inc, self.kb, self.x, self.inv, part.tv_sq, part.tv_a,
            self.ls, self.lm, self.d_b, self.d_a, self.d0_a, self.h0, self.h1, part.blk_of,
            part.on_rows, self.ha, part.dense_pos, part.blk_pos, r, weight, row_meas,
            omega_min)
        return svm, sva, (float(lnr) if row >= 0 else None), int(row)


# --- one measurement set ------------------------------------------------------------------


@dataclass
class _Rows:
    """Where a layout's measurements sit: the estimator's rows before any numbers."""

    lin: list[dict[int, complex]] = field(default_factory=list)  # phasor rows over nodes
    lin_meas: list[int] = field(default_factory=list)
    zi_buses: set[str] = field(default_factory=set)
    power_meas: list[int] = field(default_factory=list)
    power_load: list[int] = field(default_factory=list)
    vm_meas: list[int] = field(default_factory=list)
    vm_node: list[int] = field(default_factory=list)


@dataclass
class _Snapshot:
    """One snapshot's numbers in the estimator's row layout."""

    beta: np.ndarray  # rotation of each phasor row onto its measured phasor
    s_along: np.ndarray  # 1/sigma along the phasor
    s_across: np.ndarray  # 1/sigma across it
    z_along: np.ndarray  # whitened measured magnitude
    pq_target: np.ndarray  # (power measurements, 2) in p.u.
    pq_scale: np.ndarray  # (power measurements, 2) 1/sigma in 1/p.u.
    vm_target: np.ndarray
    vm_scale: np.ndarray


@dataclass
class _Solution:
    u: np.ndarray  # reduced real state [Re u, Im u]
    iterations: int
    objective: float
    dof: int
    factor: Factor | _StructuredGain | None  # None: from the fused path (no bad data left)
    h: np.ndarray | None
    r: np.ndarray | None


class WlsEstimator:
    """WLS for one feeder and one measurement set; reusable across snapshots.

    Everything structural (state reduction, row layout, the maps the Jacobian is built
    from, the gain's ordering) is computed once here; :meth:`estimate` only computes
    numbers, and :meth:`estimate_batch` runs many snapshots of the same set.

    Args:
        feeder: the feeder.
        layout: the measurements (their values are not read): anything with ``id``,
            ``kind``, ``bus``, ``phase`` and ``element``, such as parsed
            :class:`~grid.measurements.Measurement` objects or a plan's measurements.
        options: estimator settings.

    Raises:
        InvalidMeasurement: measurements the estimator cannot place on the feeder.
    """

    def __init__(self, feeder: Feeder, layout: Sequence[MeasurementLike],
                 options: WlsOptions | None = None, state: FeederState | None = None) -> None:
        self.feeder = feeder
        self.options = options or WlsOptions()
        self.state = state or feeder.default_state
        self.net = _network(feeder, self.state)
        self.key = layout_key(layout)
        self.ids = [m.id for m in layout]
        self.n_meas = len(layout)
        n_values = [len(CHANNELS.get(m.kind, ())) for m in layout]
        n_sigmas = [len(SIGMA_KEYS.get(m.kind, ())) for m in layout]
        self._value_slots = np.asarray([2 * k + i for k, c in enumerate(n_values)
                                        for i in range(c)], dtype=np.intp)
        self._sigma_slots = np.asarray([2 * k + i for k, c in enumerate(n_sigmas)
                                        for i in range(c)], dtype=np.intp)
        self._perm: np.ndarray | None = None
        # the layout's structural verdict: None until its first unobservable snapshot,
        # then the nodes no values can determine ([]: none, checked per snapshot)
        self.structurally_unobservable: list[str] | None = None
        self._build(layout)

    # --- structure ---------------------------------------------------------------------

    def _classify(self, layout: Sequence[MeasurementLike]) -> _Rows:
        """Place every measurement of the layout on the feeder, gathering every problem.

        Raises:
            InvalidMeasurement: measurements the estimator cannot place on the feeder.
        """
        f = self.feeder
        problems: list[str] = []
        out = _Rows()
        for k, m in enumerate(layout):
            if m.kind in ("voltage_phasor", "voltage_magnitude"):
                node = f.node_index.get(f"{m.bus}.{m.phase}")
                if node is None:
                    problems.append(f"measurement {m.id!r}: no node {m.bus}.{m.phase}")
                elif m.kind == "voltage_phasor":
                    out.lin.append({node: 1.0 + 0j})
                    out.lin_meas.append(k)
                else:
                    out.vm_meas.append(k)
                    out.vm_node.append(node)
            elif m.kind == "current_phasor":
                row = self._current_row(m, problems)
                if row is not None:
                    out.lin.append(row)
                    out.lin_meas.append(k)
            elif m.kind == "zero_injection":
                if str(m.bus) not in f.bus_nodes:
                    problems.append(f"measurement {m.id!r}: unknown bus {m.bus!r}")
                elif str(m.bus) == f.source_bus or m.bus in f.load_buses:
                    problems.append(f"measurement {m.id!r}: bus {m.bus} has a load or the "
                                    "source, it cannot be a zero-injection bus")
                else:
                    out.zi_buses.add(str(m.bus))
            elif m.kind == "power":
                li = f.load_index.get(str(m.element).lower())
                if li is None:
                    problems.append(f"measurement {m.id!r}: unknown load {m.element!r}")
                else:
                    out.power_meas.append(k)
                    out.power_load.append(li)
            elif m.kind in DISCRETE_KINDS:
                continue  # the state: already in the admittance this estimator uses
            else:
                problems.append(f"measurement {m.id!r}: WLS cannot use type {m.kind!r}")
        if problems:
            raise InvalidMeasurement(problems)
        return out

    def _build(self, layout: Sequence[MeasurementLike]) -> None:
        f = self.feeder
        net = self.net
        rows = self._classify(layout)
        lin, lin_meas, zi_buses = rows.lin, rows.lin_meas, rows.zi_buses
        power_meas, power_load = rows.power_meas, rows.power_load
        vm_meas, vm_node = rows.vm_meas, rows.vm_node
        self._power_load = np.asarray(power_load, dtype=int)

        # reduced state u = [V_source, I, j_free]
        n, ne, ns = net.n, net.ne, len(net.src)
        self.free_nodes = np.asarray(
            [nd for b in f.bus_names if b not in zi_buses and b not in f.load_buses
             and b != f.source_bus for nd in f.bus_nodes[b]], dtype=int)
        nf = len(self.free_nodes)
        nu = ns + ne + nf
        self.ns, self.nu, self.n_state = ns, nu, 2 * nu
        pos = np.full(n, -1)
        pos[net.other] = np.arange(len(net.other))
        tv = np.zeros((n, nu), dtype=complex)
        tv[net.src, np.arange(ns)] = 1.0
        tv[net.other, :ns] = net.z_os
        tv[net.other, ns:ns + ne] = net.z_oo @ net.inc.toarray()[net.other]
        if nf:
            tv[net.other, ns + ne:] = net.z_oo[:, pos[self.free_nodes]]
        self.tv = tv
        # rows 2k, 2k+1: Re and Im of node k's voltage (single precision: for sigmas only)
        self.tv_real32 = _real_rows(tv).astype(np.float32)
        self.dtv = net.d_el @ tv  # element voltages
        self.el_cols = ns + np.arange(ne)  # where the element currents sit in u

        # phasor rows, complex-linear in u
        self.lin_meas = np.asarray(lin_meas, dtype=int)
        lin_v = np.zeros((len(lin), n), dtype=complex)
        for i, row in enumerate(lin):
            for j, v in row.items():
                lin_v[i, j] = v
        self.lin_u = lin_v @ tv
        self.n_lin_rows = 2 * len(lin)

        # power rows: elements of each measured load, contiguous, summed by reduceat
        self.power_meas = np.asarray(power_meas, dtype=int)
        groups = [net.load_elements[ld] for ld in power_load]
        self.pw_el = np.asarray([e for g in groups for e in g], dtype=int)
        self.pw_start = np.cumsum([0] + [len(g) for g in groups])[:-1].astype(int)
        self.pw_extra = np.asarray([e for g in groups for e in g[1:]], dtype=int)
        self.pw_extra_row = np.asarray([k for k, g in enumerate(groups) for _ in g[1:]],
                                       dtype=int)
        self.pw_row_of_el = np.repeat(np.arange(len(groups)), [len(g) for g in groups])
        self.pw_count = np.asarray([len(g) for g in groups], dtype=float)
        # row gathers of the hot path, once
        self.dtv_pw = self.dtv[self.pw_el]
        self.dtv_first = self.dtv[self.pw_el[self.pw_start]] if len(groups) else self.dtv[:0]
        self.dtv_extra = self.dtv[self.pw_extra]
        self.vm_meas = np.asarray(vm_meas, dtype=int)
        self.vm_node = np.asarray(vm_node, dtype=int)
        self.tv_vm = tv[self.vm_node]
        self.split_a, self.split_b, self.split_k = net.split_pairs
        split_a = self.split_a
        self.split_els = np.concatenate([self.split_a, self.split_b])
        self.split_idx = np.arange(len(self.split_els))
        self.split_col = self.el_cols[self.split_els]
        self.dtv_split = self.dtv[self.split_els]
        n_nl = 2 * len(power_meas) + len(vm_node) + 2 * len(split_a)
        self.n_rows = self.n_lin_rows + n_nl
        self.row_meas = np.concatenate([
            np.repeat(self.lin_meas, 2), np.repeat(self.power_meas, 2), self.vm_meas,
            np.full(2 * len(split_a), -1)]).astype(int)
        self._build_entries()

    def _current_row(self, m: MeasurementLike, problems: list[str]) -> dict[int, complex] | None:
        f = self.feeder
        try:
            br = f.branch(str(m.element))
        except KeyError:
            problems.append(f"measurement {m.id!r}: unknown element {m.element!r}")
            return None
        if m.bus == br.bus1:
            term, offset = br.nodes1, 0
        elif m.bus == br.bus2:
            term, offset = br.nodes2, len(br.nodes1)
        else:
            problems.append(f"measurement {m.id!r}: element {br.name} does not touch bus {m.bus}")
            return None
        pos = [i for i, nd in enumerate(term) if f.node_phase[nd] == m.phase]
        if not pos:
            problems.append(f"measurement {m.id!r}: element {br.name} has no phase {m.phase}")
            return None
        r = offset + pos[0]
        vb = f.v_base_v
        yp = f.branch_yprim_s(br, self.state)
        return {nd: complex(yp[r, c] * vb[nd]) for c, nd in enumerate(br.nodes)
                if yp[r, c] != 0}

    # --- numbers of one snapshot ---------------------------------------------------------

    def _snapshot(self, measurements: Sequence[Any]) -> _Snapshot:
        """Whitening and targets of every row from the measured values and sigmas."""
        vals = np.zeros(2 * self.n_meas)
        sigs = np.ones(2 * self.n_meas)
        if isinstance(measurements, MeasurementBlock) and (
                measurements.layout.key is self.key or measurements.layout.key == self.key):
            # the block's rows are the measurements' values and sigmas, concatenated
            vals[self._value_slots] = measurements.values
            sigs[self._sigma_slots] = measurements.sigmas
        else:
            if [m.id for m in measurements] != self.ids:
                raise ValueError("the measurements differ from this estimator's layout; build "
                                 "a WlsEstimator for them (or call estimate_wls)")
            try:
                vals[self._value_slots] = np.fromiter(
                    chain.from_iterable(m.values for m in measurements), float,
                    len(self._value_slots))
                sigs[self._sigma_slots] = np.fromiter(
                    chain.from_iterable(m.sigmas for m in measurements), float,
                    len(self._sigma_slots))
            except ValueError as exc:
                raise InvalidMeasurement([f"measurement values or sigmas do not match their "
                                          f"types: {exc}"]) from exc
        bad, *rows = _wls_kernels.snapshot_rows(vals.reshape(-1, 2), sigs.reshape(-1, 2),
                                                self.lin_meas, self.power_meas, self.vm_meas,
                                                KW_PER_PU)
        if bad.any():
            raise InvalidMeasurement([f"measurement {self.ids[k]!r}: values must be finite and "
                                      "sigmas positive" for k in np.flatnonzero(bad)])
        return _Snapshot(*rows)

    def _linear(self, snap: _Snapshot, weight: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Whitened Jacobian of the phasor rows and their whitened measured values."""
        return _wls_kernels.linear_rows(snap.beta, self.lin_u, snap.s_along, snap.s_across,
                                        snap.z_along, weight)

    def _nonlinear(self, u: np.ndarray, snap: _Snapshot, weight: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
        """Whitened Jacobian and residual of the power, magnitude and split rows at ``u``."""
        nu = self.nu
        cur = u[self.el_cols]
        vol = self.dtv @ u
        s_el = vol * np.conj(cur)
        # dS/du of every element is conj(I) dU + U conj(dI): a dense part from the element
        # voltage, conj(I) * dtv, and U at the element's own current
        npw = len(self.power_meas)
        nv = len(self.vm_node)
        ns_ = len(self.split_a)
        h = np.empty((2 * npw + nv + 2 * ns_, 2 * nu))
        res = np.empty(len(h))
        if npw:
            sel = self.pw_el
            first = sel[self.pw_start]
            sc = snap.pq_scale * weight[:2 * npw].reshape(npw, 2)
            s_m = s_el[first]
            c_i = np.conj(cur[first])
            dt = self.dtv_first
            a_p = (sc[:, 0] * c_i)[:, None] * dt
            a_q = (sc[:, 1] * c_i)[:, None] * dt
            if len(self.pw_extra):
                ex, er = self.pw_extra, self.pw_extra_row
                c_x = np.conj(cur[ex])[:, None] * self.dtv_extra
                np.add.at(a_p, er, sc[er, 0:1] * c_x)
                np.add.at(a_q, er, sc[er, 1:2] * c_x)
                np.add.at(s_m, er, s_el[ex])
            hp = h[:2 * npw].reshape(npw, 2, 2 * nu)
            hp[:, 0] = np.conj(a_p).view(np.float64)
            hp[:, 1] = (1j * np.conj(a_q)).view(np.float64)
            r_, c_ = self.pw_row_of_el, 2 * self.el_cols[sel]
            ur, ui = vol[sel].real, vol[sel].imag
            hp[r_, 0, c_] += ur * sc[r_, 0]
            hp[r_, 0, c_ + 1] += ui * sc[r_, 0]
            hp[r_, 1, c_] += ui * sc[r_, 1]
            hp[r_, 1, c_ + 1] -= ur * sc[r_, 1]
            rp = res[:2 * npw].reshape(npw, 2)
            rp[:, 0] = snap.pq_target[:, 0] - s_m.real
            rp[:, 1] = snap.pq_target[:, 1] - s_m.imag
            rp *= sc
        if nv:
            vn = self.tv_vm @ u
            va = np.maximum(np.abs(vn), 1e-12)
            sc_v = snap.vm_scale * weight[2 * npw:2 * npw + nv]
            g = (np.conj(vn) / va * sc_v)[:, None] * self.tv_vm
            h[2 * npw:2 * npw + nv] = np.conj(g).view(np.float64)
            res[2 * npw:2 * npw + nv] = (snap.vm_target - va) * sc_v
        if ns_:
            h[2 * npw + nv:], res[2 * npw + nv:] = self._split_rows(
                cur, vol, s_el, weight[2 * npw + nv:])
        return h, res

    def _split_rows(self, cur: np.ndarray, vol: np.ndarray, s_el: np.ndarray,
                    weight: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rows ``F = S_a g(|U_b|) - S_b g(|U_a|)`` (P and Q) of the phase splits."""
        nu = self.nu
        k2 = len(self.split_a)
        els = self.split_els
        dt = self.dtv_split
        u_e = vol[els]
        # dS/dx (complex) and d|U|/dx of the split elements, x interleaving Re u, Im u
        ca = np.conj(cur[els])[:, None] * dt
        ds = np.empty((len(els), 2 * nu), dtype=complex)
        ds[:, 0::2] = ca
        ds[:, 1::2] = 1j * ca
        ds[self.split_idx, 2 * self.split_col] += u_e
        ds[self.split_idx, 2 * self.split_col + 1] -= 1j * u_e
        absu = np.maximum(np.abs(u_e), 1e-12)
        dabs = np.conj((np.conj(u_e) / absu)[:, None] * dt).view(np.float64)
        k = self.split_k  # (pairs, 2): exponents of P and Q
        ua, ub = absu[:k2, None], absu[k2:, None]
        ga, gb = ua ** k, ub ** k
        dga, dgb = k * ua ** (k - 1), k * ub ** (k - 1)
        sa = np.stack([s_el[els[:k2]].real, s_el[els[:k2]].imag], axis=1)
        sb = np.stack([s_el[els[k2:]].real, s_el[els[k2:]].imag], axis=1)
        sw = weight.reshape(k2, 2) / self.options.structural_sigma_pu
        lin = gb[:, :, None] * ds[None, :k2].transpose(1, 0, 2)[:, [0, 0]] \
            - ga[:, :, None] * ds[None, k2:].transpose(1, 0, 2)[:, [0, 0]]
        hs = np.empty((k2, 2, 2 * nu))
        hs[:, 0] = lin[:, 0].real
        hs[:, 1] = lin[:, 1].imag
        hs += ((sa * dgb)[:, :, None] * dabs[k2:, None, :]
               - (sb * dga)[:, :, None] * dabs[:k2, None, :])
        hs *= sw[:, :, None]
        fs = sa * gb - sb * ga
        return hs.reshape(2 * k2, 2 * nu), -(fs * sw).ravel()

    # --- Gauss-Newton ----------------------------------------------------------------------

    def _start(self, snap: _Snapshot, start: np.ndarray | None) -> np.ndarray:
        """The start of Gauss-Newton in reduced coordinates.

        The source voltages and element voltages come from ``start`` (the no-load profile
        if None); each measured load's element currents are its measured power at those
        voltages (shared equally among its elements), unmeasured ones and the free
        injections start at zero; a few sweeps then put the currents at the voltages they
        make (a rough power flow). Currents from the injections of an approximate
        profile would be far worse: its voltage differences meet admittances of hundreds
        of p.u.
        """
        net = self.net
        return _wls_kernels.start_state(self._start_voltages(start), net.src, self.nu,
                                        snap.pq_target, self.pw_row_of_el, self.pw_count,
                                        self.pw_el, net.el_from, net.el_to, self.el_cols,
                                        self.dtv_pw, _START_SWEEPS)

    def _start_voltages(self, start: np.ndarray | None) -> np.ndarray:
        """The node voltages to start from: ``start``, checked, or the no-load profile."""
        net = self.net
        if start is None:
            return net.v_flat
        v = np.asarray(start)
        if v.shape != (net.n,) or not np.isfinite(v).all():
            raise ValueError(f"start must hold {net.n} finite complex node voltages (p.u.)")
        return np.ascontiguousarray(v, dtype=complex)

    @property
    def dense(self) -> bool:
        """Whether the reduced gain is factorized densely (LAPACK) or sparsely (SuperLU)."""
        mode = self.options.factorization
        return self.n_state <= _DENSE_MAX if mode == "auto" else mode == "dense"

    def _solve(self, snap: _Snapshot, x0: np.ndarray, weight: np.ndarray) -> _Solution:
        """Gauss-Newton from ``x0`` with the gain ``options.gain`` names.

        The structured gain where it applies and leaves no doubt about observability,
        the exact gain otherwise (whose first factorization decides observability).
        """
        if self.options.gain == "structured":
            sol = self._solve_structured(snap, x0, weight)
            if sol is not None:
                return sol
        return self._solve_exact(snap, x0, weight)

    def _solve_exact(self, snap: _Snapshot, x0: np.ndarray, weight: np.ndarray) -> _Solution:
        """Gauss-Newton from ``x0`` with the exact (dense) gain.

        The first factorization decides observability.
        """
        opts = self.options
        nl0 = self.n_lin_rows
        h_lin, z_lin = self._linear(snap, weight[:nl0])
        g_lin = h_lin.T @ h_lin
        x = x0.copy()
        step = prev_step = math.inf
        n_fac = 0
        fac: Factor | None = None
        for it in range(1, opts.max_iterations + 1):
            h_nl, r_nl = self._nonlinear(x.view(complex), snap, weight[nl0:])
            r_lin = z_lin - h_lin @ x
            # keep the gain (chord step) only once two gains were factorized, the update is
            # small and the last kept gain did contract the update well
            if n_fac < 2 or step > _CHORD_STEP_PU or step > 0.05 * prev_step:
                gain = g_lin + h_nl.T @ h_nl
                fac = self._factor(gain, check=it == 1)
                n_fac += 1
            dx = fac.solve(h_lin.T @ r_lin + h_nl.T @ r_nl)
            if not np.isfinite(dx).all():
                raise ConvergenceError(f"WLS diverged at iteration {it}")
            x += dx
            prev_step, step = step, float(np.abs(self.tv @ dx.view(complex)).max())
            if step < opts.tolerance_pu:
                break
            if step > _DIVERGED_PU:
                raise _diverged(it, step)
        else:
            raise _not_converged(opts, step)
        # the last update is below tolerance: the last iterate's Jacobian holds at the
        # solution, and its residual carried over linearly, to second order in the update
        h = np.vstack([h_lin, h_nl])
        r = np.concatenate([r_lin, r_nl]) - h @ dx
        dof = int((weight > 0).sum()) - self.n_state
        return _Solution(u=x, iterations=it, objective=float(r @ r), dof=dof, factor=fac,
                         h=h, r=r)

    def _factor(self, gain: np.ndarray, check: bool) -> Factor:
        """Factorize the gain; at the start point, also decide observability.

        A scaled pivot below ``pivot_tolerance`` (or a failed factorization) sends the
        gain to :meth:`_unobservable_nodes`, which raises where nodes cannot be
        estimated; a gain that is merely ill conditioned goes on.
        """
        fac: Factor | None = None
        try:
            if self.dense:
                fac = _DenseCholesky(gain)
            else:
                if self._perm is None:
                    self._perm = spla.splu(sp.csc_matrix(gain), permc_spec="MMD_AT_PLUS_A",
                                           diag_pivot_thresh=0.0,
                                           options={"SymmetricMode": True}).perm_c
                fac = _SparseLU(gain, self._perm)
        except (np.linalg.LinAlgError, RuntimeError):
            fac = None
        if fac is None or (check and not fac.scaled_pivots().min() >= self.options.pivot_tolerance):
            nodes = self._unobservable_nodes(gain, fac is None)
            if nodes or fac is None:
                raise NotObservableError(nodes)
        return fac

    def _unobservable_nodes(self, gain: np.ndarray, singular: bool,
                            exact_only: bool = False) -> list[str]:
        """The nodes the measurements do not determine.

        The directions of the (Jacobi-scaled) gain with negligible eigenvalues are what
        the measurements hardly fix; along each, a node's voltage has the variance
        ``|T_V x|^2 / eigenvalue``. Nodes whose standard deviation from those directions
        exceeds ``_UNOBSERVABLE_SIGMA_PU`` cannot be estimated: an exact null direction
        gives them an astronomic one, while round-off leaves the others far below.

        Args:
            gain: the reduced gain.
            singular: its factorization failed (then at least one node is named).
            exact_only: examine the exact null directions only (none: no node named).
        """
        d = np.diagonal(gain)
        s = 1.0 / np.sqrt(np.where(d > 0, d, 1.0))
        vals, vecs = np.linalg.eigh(gain * s[:, None] * s[None, :])
        top = max(vals.max(), 1.0)
        weak = vals < (_EXACT_NULL if exact_only else self.options.pivot_tolerance) * top
        if exact_only and not weak.any():
            return []
        if not weak.any():
            weak[0] = True
        x = vecs[:, weak] * s[:, None]
        moves = np.abs(self.tv @ (x[0::2] + 1j * x[1::2])) ** 2
        var = moves @ (1.0 / np.maximum(vals[weak], 1e-16 * top))
        bad = np.flatnonzero(var > _UNOBSERVABLE_SIGMA_PU ** 2)
        if singular and not len(bad):
            bad = np.argsort(-var)[:1]
        return [self.feeder.nodes[i] for i in bad]

    def _structural_verdict(self, snap: _Snapshot, x0: np.ndarray, weight: np.ndarray
                            ) -> list[str]:
        """The nodes the layout leaves undetermined whatever the values.

        The gain is taken at a generic point, ``x0`` perturbed at random (a seeded
        generator: the verdict is reproducible), so that no special value of the
        snapshot (a zero current, say) can make a direction null; only its exact null
        directions are examined. Those come from what the layout measures, not from the
        numbers: the linear rows only rotate and scale with the values, the power,
        magnitude and split rows keep their rank at any point with non-zero voltages.
        """
        rng = np.random.default_rng(0)
        u = x0.view(complex)
        noise = rng.standard_normal((2, len(u))) + 1j * rng.standard_normal((2, len(u)))
        u = u * (1.0 + 0.1 * noise[0]) + 1e-3 * noise[1]
        nl0 = self.n_lin_rows
        h_lin, _ = self._linear(snap, weight[:nl0])
        h_nl, _ = self._nonlinear(u, snap, weight[nl0:])
        return self._unobservable_nodes(h_lin.T @ h_lin + h_nl.T @ h_nl, False, exact_only=True)

    # --- the structured chord gain (see _StructuredGain) -------------------------------------

    def _build_entries(self) -> None:
        """Where every nonlinear row's dependence on an element sits: its entries.

        A row's exact derivative is ``Re(sum_e alpha_e dU_e + beta_e dI_e)`` over the
        elements it touches (``dU_e = dtv_e du``); an entry is one (row, element) pair.
        Order: power rows' P, their Q, then the phase splits' P (element a, b) and Q.
        """
        net = self.net
        npw, nv, k2 = len(self.power_meas), len(self.vm_node), len(self.split_a)
        r_pw = 2 * self.pw_row_of_el
        r_sp = 2 * npw + nv + np.arange(2 * k2)  # pair p's P row, then its Q row
        self.ent_row = np.concatenate([r_pw, r_pw + 1, r_sp, r_sp])
        self.ent_el = np.concatenate([self.pw_el, self.pw_el, np.repeat(self.split_a, 2),
                                      np.repeat(self.split_b, 2)]).astype(int)
        el_load = np.full(net.ne, -1)
        for k, els in enumerate(net.load_elements):
            el_load[els] = k
        self.el_load = el_load
        self.row_load = np.concatenate([np.repeat(np.asarray(self._power_load, dtype=int), 2),
                                        np.full(nv, -1),
                                        np.repeat(el_load[self.split_a], 2)]).astype(int)
        self.tv_real = _real_rows(self.tv)
        self._partitions: dict[bytes, _Partition | None] = {}

    def _partition(self, w_nl: np.ndarray) -> _Partition | None:
        """The b/a split of the state for the active nonlinear rows (cached per set).

        None where the structured gain does not pay: no load block, or an ``a`` part
        so large that its Schur complement costs what the dense gain does.
        """
        active = w_nl > 0
        key = active.tobytes()
        if key in self._partitions:
            return self._partitions[key]
        net = self.net
        npw, nv, nl0 = len(self.power_meas), len(self.vm_node), self.n_lin_rows
        is_blk = np.zeros(len(w_nl), dtype=bool)
        is_blk[:2 * npw] = True
        measured = sorted({int(self._power_load[i]) for i in range(npw) if active[2 * i]})
        b_els = [net.load_elements[ld][0] for ld in measured if len(net.load_elements[ld]) == 1]
        b_cplx = np.asarray([self.ns + e for e in b_els], dtype=int)
        a_cplx = np.setdiff1d(np.arange(self.nu), b_cplx)
        if not len(b_cplx) or len(a_cplx) > max(128, len(b_cplx) // 2):
            self._partitions[key] = None
            return None
        blk_of_el = np.full(net.ne, -1)
        blk_of_el[b_els] = np.arange(len(b_els))
        a_of_col = np.full(self.nu, -1)
        a_of_col[a_cplx] = np.arange(len(a_cplx))
        blk_rows = np.flatnonzero(active & is_blk)
        pos_row = np.full(len(w_nl), -1)
        pos_row[blk_rows] = np.arange(len(blk_rows))
        ent_keep = np.flatnonzero(active[self.ent_row] & is_blk[self.ent_row])
        ent_pos = pos_row[self.ent_row[ent_keep]]
        ent_el = self.ent_el[ent_keep]
        row_blk = np.full(len(blk_rows), -1)
        on_b = blk_of_el[ent_el] >= 0
        row_blk[ent_pos[on_b]] = blk_of_el[ent_el[on_b]]
        on_b_lin = np.repeat((self.lin_u[:, b_cplx] != 0).any(axis=1), 2)
        on_b_vm = (self.tv_vm[:, b_cplx] != 0).any(axis=1)
        dense_on_b = np.concatenate([on_b_lin, on_b_vm,
                                     np.ones(2 * len(self.split_a), dtype=bool)])
        rows_b = np.flatnonzero(dense_on_b).astype(np.int64)
        rows_a = np.flatnonzero(~dense_on_b).astype(np.int64)
        dense_pos = np.concatenate([np.arange(nl0), nl0 + 2 * npw + np.arange(nv),
                                    np.full(2 * len(self.split_a), -1)]).astype(np.int64)
        b_inc = net.inc[net.other][:, b_els].tocsc()
        b_inc.sort_indices()
        part = _Partition(
            b_idx=np.concatenate([2 * b_cplx, 2 * b_cplx + 1]),
            a_idx=np.stack([2 * a_cplx, 2 * a_cplx + 1], axis=1).ravel(),
            a_cplx=a_cplx, blk_rows=blk_rows, row_blk=row_blk, ent_keep=ent_keep,
            ent_pos=ent_pos, ent_on_b=on_b,
            ent_a_col=np.where(on_b, -1, a_of_col[self.ns + ent_el]),
            keep_el=ent_el.astype(np.int64),
            own_col=self.el_cols[ent_el].astype(np.int64), nblk=len(b_cplx),
            on_rows=np.flatnonzero(row_blk >= 0), blk_of=row_blk[row_blk >= 0],
            n_nodes=net.n,
            tv_sq=np.vstack([self.tv[:, b_cplx].real ** 2, self.tv[:, b_cplx].imag ** 2,
                             -self.tv[:, b_cplx].real * self.tv[:, b_cplx].imag]
                            ).astype(np.float32),
            b_inc=(b_inc.indptr.astype(np.int64), b_inc.indices.astype(np.int64),
                   b_inc.data.astype(np.float64)),
            y_rows=net.y_oo_rows,
            rows_b=rows_b, rows_a=rows_a, dense_pos=dense_pos[np.concatenate([rows_b, rows_a])],
            blk_pos=(nl0 + blk_rows).astype(np.int64),
            tv_a=np.vstack([self.tv_real[0::2], self.tv_real[1::2]])[
                :, np.stack([2 * a_cplx, 2 * a_cplx + 1], axis=1).ravel()])
        self._partitions[key] = part
        return part

    def _solve_structured(self, snap: _Snapshot, x0: np.ndarray, weight: np.ndarray
                          ) -> _Solution | None:
        """Gauss-Newton with the exact gradient and the structured chord gain.

        None where the structured gain does not apply or its first factorization leaves
        any doubt about observability (a failed block or a small scaled pivot): the
        exact gain then decides.
        """
        opts = self.options
        nl0 = self.n_lin_rows
        part = self._partition(weight[nl0:])
        if part is None:
            return None
        h_lin, z_lin = self._linear(snap, weight[:nl0])
        x = x0.copy()
        w = weight[nl0:]
        npw, nv, k2 = len(self.power_meas), len(self.vm_node), len(self.split_a)
        sc = snap.pq_scale * w[:2 * npw].reshape(npw, 2)
        sw = w[2 * npw + nv:].reshape(k2, 2) / opts.structural_sigma_pu
        vm_sc = snap.vm_scale * w[2 * npw:2 * npw + nv]
        r_nl = np.empty(2 * npw + nv + 2 * k2)
        r_lin = np.empty(nl0)
        dx = np.empty(2 * self.nu)
        # the gains and the iterations on them, compiled: what their NumPy calls cost was
        # most of a snapshot's time (dsse bench --only wls)
        try:
            status, it, step, *gain = _wls_kernels.structured_iterations(
                x, opts.max_iterations, _STRUCTURED_KEEP_PU, opts.tolerance_pu, _DIVERGED_PU,
                _ANDERSON_MEMORY, opts.pivot_tolerance, self.dtv, self.el_cols, self.pw_el,
                self.pw_row_of_el, snap.pq_target, sc, self.split_a, self.split_b,
                self.split_k, sw, self.tv_vm, snap.vm_target, vm_sc, h_lin, z_lin,
                self.ent_row, self.ent_el, self.tv, part.arrays, len(part.blk_rows),
                part.nblk, r_nl, r_lin, dx)
        except np.linalg.LinAlgError:
            return None
        if status in (_wls_kernels.CHORD_DOUBT, _wls_kernels.CHORD_NOT_FINITE):
            return None
        if status == _wls_kernels.CHORD_DIVERGED:
            raise _diverged(it, step)
        if status == _wls_kernels.CHORD_EXHAUSTED:
            raise _not_converged(opts, step)
        fac = _StructuredGain(part, tuple(gain))
        # the last update is small: the residual carried over linearly
        r, objective = _wls_kernels.carried_residual(
            r_lin, r_nl, fac.d, dx, npw, part.blk_pos, part.on_rows, part.blk_of, fac.h0,
            fac.h1, fac.ha, part.b_idx, part.a_idx)
        dof = int(np.count_nonzero(weight > 0)) - self.n_state
        return _Solution(u=x, iterations=it, objective=float(objective), dof=dof, factor=fac,
                         h=fac.d, r=r)

    # --- statistics ------------------------------------------------------------------------

    def _statistics(self, sol: _Solution, weight: np.ndarray) -> dict[str, Any]:
        v = self.tv @ sol.u.view(complex)
        thr = _chi2_threshold(sol.dof, self.options.chi2_confidence)
        out: dict[str, Any] = {"v": v, "svm": None, "sva": None, "lnr": None, "lnr_meas": -1,
                               "threshold": thr, "chi2_passed": bool(sol.objective <= thr)}
        if not self.options.covariance:
            return out
        if isinstance(sol.factor, _StructuredGain):
            out["svm"], out["sva"], out["lnr"], row = sol.factor.statistics(
                v, sol.r, weight, self.row_meas, self.options.omega_min)
            if row >= 0:
                out["lnr_meas"] = int(self.row_meas[row])
            return out
        yh = sol.factor.covariance_rows(sol.h.astype(np.float32))
        yv = sol.factor.covariance_rows(self.tv_real32)
        yr, yi = yv[0::2], yv[1::2]
        out["svm"], out["sva"] = polar_sigmas(
            v, np.einsum("ij,ij->i", yr, yr, dtype=np.float64),
            np.einsum("ij,ij->i", yi, yi, dtype=np.float64),
            np.einsum("ij,ij->i", yr, yi, dtype=np.float64))
        omega = 1.0 - np.einsum("ij,ij->i", yh, yh, dtype=np.float64)
        ok = (omega > self.options.omega_min) & (weight > 0) & (self.row_meas >= 0)
        if ok.any():
            rn = np.where(ok, np.abs(sol.r) / np.sqrt(np.where(ok, omega, 1.0)), -1.0)
            i = int(np.argmax(rn))
            out["lnr"] = float(rn[i])
            out["lnr_meas"] = int(self.row_meas[i])
        return out

    # --- one estimate in one compiled call ---------------------------------------------------

    @cached_property
    def _fused(self) -> tuple[tuple, tuple, tuple, tuple] | None:
        """What :func:`~grid._wls_kernels.structured_estimate` takes that the layout fixes.

        None where that path does not apply: another gain, or no structured gain for the
        full set of rows.
        """
        opts = self.options
        if opts.gain != "structured":
            return None
        part = self._partition(np.ones(self.n_rows - self.n_lin_rows))
        if part is None:
            return None
        net = self.net
        lay = (self.lin_meas, self.power_meas, self.vm_meas, self._value_slots,
               self._sigma_slots, net.src, self.pw_row_of_el, self.pw_count, self.pw_el,
               net.el_from, net.el_to, self.el_cols, self.dtv_pw, self.lin_u, self.dtv,
               self.split_a, self.split_b, self.split_k, self.tv_vm, self.ent_row,
               self.ent_el, self.tv, self.row_meas)
        parts = part.arrays
        ints = (int(self.n_meas), int(self.nu), _START_SWEEPS, int(opts.max_iterations),
                _ANDERSON_MEMORY, len(part.blk_rows), int(part.nblk), int(opts.covariance))
        reals = (float(KW_PER_PU), _STRUCTURED_KEEP_PU, float(opts.tolerance_pu), _DIVERGED_PU,
                 float(opts.structural_sigma_pu), float(opts.pivot_tolerance),
                 float(opts.omega_min))
        return lay, parts, ints, reals

    def _estimate_fused(self, measurements: Sequence[Any], start: np.ndarray | None
                        ) -> tuple[_Solution, dict[str, Any]] | None:
        """The solution and statistics of every row in one compiled call, or None.

        The fast path of :meth:`estimate`: the same kernels in the same order as
        :meth:`_solve_structured` and :meth:`_statistics`, without the Python between
        them. None sends the snapshot down the general path, which then also names what
        is wrong with it: a snapshot not in the layout's own block form, bad values, a
        feeder known to be unobservable, or one the structured gain does not settle.
        """
        args = self._fused
        if (args is None or self.structurally_unobservable
                or not isinstance(measurements, MeasurementBlock)
                or not (measurements.layout.key is self.key
                        or measurements.layout.key == self.key)):
            return None
        values = np.ascontiguousarray(measurements.values, dtype=float)
        sigmas = np.ascontiguousarray(measurements.sigmas, dtype=float)
        if values.shape != self._value_slots.shape or sigmas.shape != self._sigma_slots.shape:
            return None
        try:
            (status, x, it, objective, v, svm, sva, lnr,
             row) = _wls_kernels.structured_estimate(values, sigmas,
                                                     self._start_voltages(start), *args)
        except np.linalg.LinAlgError:
            return None
        if status != _wls_kernels.FUSED_DONE:
            return None
        dof = self.n_rows - self.n_state
        thr = _chi2_threshold(dof, self.options.chi2_confidence)
        sol = _Solution(u=x, iterations=int(it), objective=float(objective), dof=dof,
                        factor=None, h=None, r=None)
        cov = self.options.covariance
        stats = {"v": v, "svm": svm if cov else None, "sva": sva if cov else None,
                 "lnr": float(lnr) if row >= 0 else None,
                 "lnr_meas": int(self.row_meas[row]) if row >= 0 else -1, "threshold": thr,
                 "chi2_passed": bool(objective <= thr)}
        return sol, stats

    # --- public --------------------------------------------------------------------------

    def estimate(self, measurements: Sequence[Any], start: np.ndarray | None = None
                 ) -> Estimate:
        """Estimate one snapshot of this measurement set.

        Args:
            measurements: parsed measurements, in the layout's order.
            start: complex node voltages (p.u.) to start from; the no-load profile if None.

        Raises:
            NotObservableError: the measurements do not determine every node.
            ConvergenceError: Gauss-Newton did not converge.
            InvalidMeasurement: non-finite values or non-positive sigmas.
            ValueError: the measurements are not this estimator's layout, or a bad start.
        """
        t0 = time.perf_counter()
        opts = self.options
        weight = np.ones(self.n_rows)
        snap: _Snapshot | None = None
        fused = self._estimate_fused(measurements, start)
        if fused is not None:
            sol, stats = fused
        else:
            snap = self._snapshot(measurements)
            if self.structurally_unobservable:
                raise NotObservableError(self.structurally_unobservable)
            x0 = self._start(snap, start)
            try:
                sol = self._solve(snap, x0, weight)
            except NotObservableError:
                if self.structurally_unobservable is None:
                    self.structurally_unobservable = self._structural_verdict(snap, x0, weight)
                raise
            stats = self._statistics(sol, weight)
        removed: list[str] = []
        while (opts.bad_data and opts.covariance and not stats["chi2_passed"]
               and len(removed) < opts.max_bad_data and stats["lnr"] is not None
               and stats["lnr"] > opts.lnr_threshold):
            if snap is None:
                snap = self._snapshot(measurements)
            k = stats["lnr_meas"]
            trial = weight.copy()
            trial[self.row_meas == k] = 0.0
            try:
                sol2 = self._solve(snap, sol.u, trial)
            except (NotObservableError, ConvergenceError):
                break  # without it the snapshot cannot be estimated: keep it
            removed.append(self.ids[k])
            weight, sol = trial, sol2
            stats = self._statistics(sol, weight)
        lnr = stats["lnr"]
        diag = WlsDiagnostics(
            iterations=sol.iterations, objective=sol.objective,
            chi2_threshold=stats["threshold"], chi2_passed=stats["chi2_passed"],
            degrees_of_freedom=sol.dof, largest_normalized_residual=lnr,
            largest_residual_id=self.ids[stats["lnr_meas"]] if lnr is not None else None,
            converged=True, bad_data_removed=removed)
        est = Estimate(feeder=self.feeder, v_pu=stats["v"], method="wls",
                       sigma_vm_pu=stats["svm"], sigma_va_deg=stats["sva"], observable=True,
                       reason="WLS", wls=diag, elapsed_ms=(time.perf_counter() - t0) * 1e3)
        if stats.get("no_sigmas"):
            est.warn("no_sigmas", f"WLS gives no node standard deviations on this feeder: "
                     f"{stats['no_sigmas']}; its chi-square test and normalized residuals "
                     "stand")
        return est

    def estimate_batch(self, batch: Sequence[Sequence[Any]],
                       starts: Sequence[np.ndarray | None] | None = None
                       ) -> list[Estimate | NotObservableError | ConvergenceError]:
        """Estimate many snapshots of this measurement set.

        Args:
            batch: the snapshots, each in the layout's order.
            starts: a start per snapshot (or None for the no-load profile).

        Returns:
            Each snapshot's estimate, or the error that stopped it, in order.

        Raises:
            InvalidMeasurement, ValueError: as :meth:`estimate`, for the first bad snapshot.
        """
        starts = list(starts) if starts is not None else [None] * len(batch)
        if len(starts) != len(batch):
            raise ValueError("starts and batch differ in length")
        out: list[Estimate | NotObservableError | ConvergenceError] = []
        for ms, st in zip(batch, starts, strict=True):
            try:
                out.append(self.estimate(ms, st))
            except (NotObservableError, ConvergenceError) as exc:
                out.append(exc)
        return out


# --- the sparse constrained formulation -----------------------------------------------------


class SparseWlsEstimator(WlsEstimator):
    """WLS in the full state ``x = [V, I]`` with Kirchhoff's law as linear constraints.

    The reduced state of :class:`WlsEstimator` needs the dense inverse of the admittance
    matrix, whose cost grows with the cube of the node count. Here nothing is reduced:
    the state holds every node voltage and every load element current, the measurement
    rows are sparse in it, and Kirchhoff's law at every node with a known injection
    (``Y V - inc I = 0``; the source's and the free injections' nodes have no such row)
    is kept exactly by Gauss-Newton on the equality-constrained problem. Each iteration
    solves the sparse KKT system::

        [ H^T H   C^T ] [dx]   [H^T r ]
        [ C       0   ] [ l] = [ -C x ]

    with SuperLU. The measurement rows, their whitening, the start and the chi-square
    test are those of the reduced formulation, so both give the same estimate.

    Statistics: ``Cov(x)`` is the upper-left block of the KKT inverse; node standard
    deviations come from solves for the voltage columns (in chunks), normalized
    residuals from solves for the largest residuals' rows only (the largest normalized
    residual is among them in practice). Observability: a singular or numerically
    singular KKT matrix; the nodes named are those a null direction (found by inverse
    iteration) moves.

    Args:
        feeder: the feeder.
        layout: the measurements (values not read).
        options: estimator settings.
        state: the feeder's discrete state (taps, capacitors, switches).
    """

    _LNR_ROWS = 24  # rows whose normalized residual is computed
    _fused = None  # no structured gain here: every snapshot takes the general path

    def _build(self, layout: Sequence[MeasurementLike]) -> None:
        f = self.feeder
        net = self.net
        rows = self._classify(layout)
        lin_rows, lin_meas, zi_buses = rows.lin, rows.lin_meas, rows.zi_buses
        power_meas, power_load = rows.power_meas, rows.power_load
        vm_meas, vm_node = rows.vm_meas, rows.vm_node
        n, ne = net.n, net.ne
        self.nu = n + ne
        self.n_state_full = 2 * self.nu
        free = {nd for b in f.bus_names if b not in zi_buses and b not in f.load_buses
                and b != f.source_bus for nd in f.bus_nodes[b]}
        self.free_nodes = np.asarray(sorted(free), dtype=int)
        keep = np.ones(n, dtype=bool)
        keep[net.src] = False
        keep[self.free_nodes] = False
        cons = np.flatnonzero(keep)
        self.cons_nodes = cons
        # constraints, complex rows over u = [V, I], rotated apart from stiff elements'
        # admittances (see _stiff_rotation), each scaled to unit ordinary admittance (the
        # largest entry below _STIFF_PU; a row of stiff entries alone, to its largest)
        rotation, stiff_rows = self._stiff_rotation(cons)
        c_cplx = (rotation @ sp.hstack([net.y[cons], -net.inc[cons]])).tocsr()
        c_cplx.eliminate_zeros()
        mag = abs(c_cplx)
        full = mag.max(axis=1).toarray().ravel()
        mag.data[mag.data >= _STIFF_PU] = 0.0
        ordinary = mag.max(axis=1).toarray().ravel()
        scale = 1.0 / np.maximum(np.where(ordinary > 1e-9 * full, ordinary, full), 1e-30)
        c_cplx = sp.diags(scale) @ c_cplx
        self.c_real = _real_sparse(c_cplx)
        self.n_cons = self.c_real.shape[0]
        # Gauss-Newton holds Kirchhoff's law exactly, but to _KIRCHHOFF_SIGMA in the rows
        # that stiff elements enter or the rotation recombined (see _pattern)
        stiff_rows |= full >= _STIFF_PU
        self.c_d2 = np.repeat(np.where(stiff_rows, _KIRCHHOFF_SIGMA ** 2, 0.0), 2)
        self._h_pattern: _CooPattern | None = None  # set by the first _rows
        # the augmented patterns kept: Gauss-Newton's (False) and the exact-constraint one
        self._patterns: dict[bool, _AugmentedPattern] = {}
        # reduced-formulation bookkeeping the shared code reads
        self.n_state = self.n_state_full - self.n_cons
        self.ns = len(net.src)
        self.el_cols = n + np.arange(ne)

        # phasor rows: complex-linear in V
        self.lin_meas = np.asarray(lin_meas, dtype=int)
        li, lj, lc = [], [], []
        for i, row in enumerate(lin_rows):
            for j, c in row.items():
                li.append(i)
                lj.append(j)
                lc.append(c)
        self.lin_i = np.asarray(li, dtype=int)
        self.lin_j = np.asarray(lj, dtype=int)
        self.lin_c = np.asarray(lc, dtype=complex)
        self.n_lin_rows = 2 * len(lin_rows)

        # power rows: the elements of each measured load
        self.power_meas = np.asarray(power_meas, dtype=int)
        groups = [net.load_elements[ld] for ld in power_load]
        self.pw_el = np.asarray([e for g in groups for e in g], dtype=int)
        self.pw_row_of_el = np.asarray([k for k, g in enumerate(groups) for _ in g], dtype=int)
        self.pw_count = np.asarray([len(g) for g in groups], dtype=float)
        self.vm_meas = np.asarray(vm_meas, dtype=int)
        self.vm_node = np.asarray(vm_node, dtype=int)
        self.split_a, self.split_b, self.split_k = net.split_pairs
        split_a = self.split_a
        n_nl = 2 * len(power_meas) + len(vm_node) + 2 * len(split_a)
        self.n_rows = self.n_lin_rows + n_nl
        self.row_meas = np.concatenate([
            np.repeat(self.lin_meas, 2), np.repeat(self.power_meas, 2), self.vm_meas,
            np.full(2 * len(split_a), -1)]).astype(int)
        # the Jacobian's entries at most: four a phasor coefficient, twelve a measured
        # element, two a magnitude, twenty-four a phase split
        self._rows_capacity = (4 * len(self.lin_i) + 12 * len(self.pw_el)
                               + 2 * len(self.vm_node) + 24 * len(split_a))

    def _stiff_rotation(self, cons: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
        """A unitary recombination of the Kirchhoff rows that isolates stiff admittances.

        Returns the recombination and which rows it recombined.

        A closed switch of a milliohm puts 1e6 p.u. into the Kirchhoff rows of both its
        ends, beside line admittances of some 10 p.u. Scaled to unit size, such a row
        holds Kirchhoff's law to ``_KIRCHHOFF_SIGMA`` of the switch's admittance: 1e-2 p.u.
        of current, which the estimate spent on fitting the noise (on the IEEE 123
        reference feeder it invented injections of 4e-2 p.u. at switch ends, ten times a
        load's current, and its objective fell to a third of its degrees of freedom). So
        the rows of the nodes that stiff elements join (``_STIFF_PU``) are recombined by
        the left singular vectors of those elements' admittance: the combinations it does
        not enter (Kirchhoff's law across a switch, as for one node) are scaled by the
        ordinary admittances and held to 1e-8 of those; the others hold the voltages across
        the stiff elements to 1e-8 p.u.
        """
        f, net = self.feeder, self.net
        row_of = np.full(net.n, -1)
        row_of[cons] = np.arange(len(cons))
        vb, ib = f.v_base_v, f.i_base_a
        ii, jj, vv = [], [], []
        for br in _stiff_branches(f):
            nodes = np.asarray(br.nodes, dtype=int)
            y = f.branch_yprim_s(br, self.state) * vb[nodes][None, :] / ib[nodes][:, None]
            if np.abs(y).max() >= _STIFF_PU:  # not an open switch
                ii.append(np.repeat(nodes, len(nodes)))
                jj.append(np.tile(nodes, len(nodes)))
                vv.append(y.ravel())
        if not vv:
            return sp.identity(len(cons), format="csr", dtype=complex), np.zeros(len(cons), bool)
        ys = sp.csr_matrix((np.concatenate(vv), (np.concatenate(ii), np.concatenate(jj))),
                           shape=(net.n, net.n))
        _n, label = connected_components(abs(ys) > 0, directed=False)
        touched = np.flatnonzero(np.asarray(abs(ys).sum(axis=1)).ravel() > 0)
        local = np.full(net.n, -1)
        local[touched] = np.arange(len(touched))
        dense = ys[touched][:, touched].toarray()  # the stiff elements' nodes only
        keep = np.ones(len(cons), dtype=bool)  # identity rows that stay
        ti, tj, tv = [], [], []
        for c in np.unique(label[touched]):
            members = touched[label[touched] == c]
            rows = members[row_of[members] >= 0]
            if len(rows) < 2:
                continue
            u = np.linalg.svd(dense[np.ix_(local[rows], local[members])])[0]
            r_rows = row_of[rows]
            keep[r_rows] = False  # the block's identity entries, replaced by the rotation
            ti.append(np.repeat(r_rows, len(rows)))  # row k of the block, then its columns
            tj.append(np.tile(r_rows, len(rows)))
            tv.append(np.conj(u[:len(rows), :len(rows)]).T.ravel())
        eye = np.flatnonzero(keep)
        return sp.csr_matrix((np.concatenate([np.ones(len(eye), dtype=complex), *tv]),
                              (np.concatenate([eye, *ti]), np.concatenate([eye, *tj]))),
                             shape=(len(cons), len(cons))), ~keep

    # --- rows -------------------------------------------------------------------------------

    def _rows(self, u: np.ndarray, snap: _Snapshot, weight: np.ndarray
              ) -> tuple[sp.csr_matrix, np.ndarray]:
        """Whitened Jacobian (sparse) and residual of every row at ``u``.

        One compiled call (:func:`grid._wls_kernels.sparse_rows`) where some hundred NumPy
        operations ran: 0.6 ms an iteration on the IEEE 123 reference feeder.
        """
        net = self.net
        rows, cols, vals, res = _wls_kernels.sparse_rows(
            u, weight, self._rows_capacity, self.lin_i, self.lin_j, self.lin_c,
            len(self.lin_meas), snap.beta, snap.s_along, snap.s_across, snap.z_along,
            self.pw_el, self.pw_row_of_el, net.el_from, net.el_to, self.el_cols,
            snap.pq_target.reshape(-1, 2), snap.pq_scale.reshape(-1, 2), self.vm_node,
            snap.vm_target, snap.vm_scale, self.split_a, self.split_b, self.split_k,
            self.options.structural_sigma_pu)
        pattern = self._h_pattern
        if pattern is None or not pattern.matches(rows, cols):
            pattern = self._h_pattern = _CooPattern.of(rows, cols,
                                                       (self.n_rows, self.n_state_full))
        return pattern.csr(vals), res

    # --- Gauss-Newton -----------------------------------------------------------------------

    def _start(self, snap: _Snapshot, start: np.ndarray | None) -> np.ndarray:
        """The start: voltages from ``start`` (the no-load profile if None).

        Each measured load's element currents are its measured power at those voltages,
        refined by sweeps of the sparse admittance solve.
        """
        net = self.net
        if start is None:
            v = net.v_flat.copy()
        else:
            v = np.asarray(start)
            if v.shape != (net.n,) or not np.isfinite(v).all():
                raise ValueError(f"start must hold {net.n} finite complex node voltages (p.u.)")
            v = v.astype(complex)
        u = np.zeros(self.nu, dtype=complex)
        u[:net.n] = v
        if len(self.pw_el):
            s_meas = (snap.pq_target[:, 0] + 1j * snap.pq_target[:, 1])[self.pw_row_of_el]
            share = s_meas / self.pw_count[self.pw_row_of_el]
            cols = self.el_cols[self.pw_el]
            a, b = net.el_from[self.pw_el], net.el_to[self.pw_el]
            o = net.other
            ys = net.y[o][:, net.src] @ u[net.src]
            for _ in range(_START_SWEEPS):
                u_el = u[a] - np.where(b >= 0, u[np.maximum(b, 0)], 0.0)
                ok = np.abs(u_el) > 1e-6
                u[cols[ok]] = np.conj(share[ok] / u_el[ok])
                inj = net.inc @ u[net.n:net.n + net.ne]
                u[o] = net.y_oo_lu.solve(inj[o] - ys)
        return u.view(np.float64).copy()

    def _solve(self, snap: _Snapshot, x0: np.ndarray, weight: np.ndarray) -> _Solution:
        """Gauss-Newton on the constrained problem from ``x0``."""
        opts = self.options
        x = x0.copy()
        step = prev_step = math.inf
        n_fac = 0
        lu = None
        nv2 = 2 * self.net.n
        for it in range(1, opts.max_iterations + 1):
            h, r = self._rows(x.view(complex), snap, weight)
            if (lu is None or n_fac < 2 or step > _CHORD_STEP_PU
                    or (step > _SPARSE_CHORD_CONTRACTION * prev_step
                        and step > _STALL_TOLERANCES * opts.tolerance_pu)):
                lu = self._factor_kkt(h, check=it == 1)
                n_fac += 1
                dx = lu.step(r, -(self.c_real @ x))
            else:  # the kept factor's Jacobian, this point's gradient
                dx = lu.gradient_step(h.T @ r, -(self.c_real @ x))
            if not np.isfinite(dx).all():
                raise ConvergenceError(f"WLS diverged at iteration {it}")
            x += dx
            prev_step, step = step, float(np.abs(dx[:nv2].view(complex)).max())
            if step < opts.tolerance_pu:
                break
            if (it > 2 and max(step, prev_step) < _STALL_TOLERANCES * opts.tolerance_pu
                    and step > 0.5 * prev_step):
                break  # the updates no longer shrink: the augmented solve's round-off floor
            if step > _DIVERGED_PU:
                raise _diverged(it, step)
        else:
            raise _not_converged(opts, step)
        r = r - h @ dx
        dof = int((weight > 0).sum()) - self.n_state
        return _Solution(u=x, iterations=it, objective=float(r @ r), dof=dof,
                         factor=lu, h=h, r=r)  # type: ignore[arg-type]

    def _pattern(self, h: sp.csr_matrix, exact: bool) -> _AugmentedPattern:
        """The kept pattern of Hachtel's augmented matrix for ``h`` (anew where ``h``'s differs).

        Gauss-Newton's is ``[[I, H, 0], [H^T, 0, C^T], [0, C, -D^2]]``; ``exact`` gives
        the one with exact constraints the covariance is read from
        (:meth:`_selected_covariance`).

        The normal equations ``H^T H`` square the conditioning: a PMU reading the current
        of a switch of a tenth of a milliohm puts ``(y / sigma)^2`` of 1e15 beside entries
        of 1e4, and no factorization of that is accurate. The augmented system holds
        ``H`` itself, so its conditioning is that of the measurements. The constraint
        block ``-D^2`` is diagonal: ``d`` = ``_KIRCHHOFF_SIGMA`` in the unit-scaled rows
        that a stiff element enters or :meth:`_stiff_rotation` recombined, where it holds
        Kirchhoff's law to the precision the admittances are known to (OpenDSS's own
        solution meets it to about 1e-9; exact, the stiffest directions would be resolved
        from round-off instead of from the measurements), and 0 in every other row, which
        holds exactly. Held only to 1e-8 of their admittances, those rows left free a
        direction that only a shunt restores: the zero-sequence voltage of IEEE 37's
        three-wire system, which its lines' charging sets, fitted the PMUs' noise
        (2.9e-3 p.u. against 1.2e-4 in the truth), and the estimate's mean squared
        magnitude error was 2.4 times the reduced formulation's on the same snapshots
        (1.8 times on the European LV feeder, 1.1 on IEEE 13).
        """
        pattern = self._patterns.get(exact)
        if pattern is None or not pattern.fits(h):
            pattern = self._patterns[exact] = _AugmentedPattern.of(
                h, self.c_real, self.c_d2, exact_nodes=self.net.n if exact else 0)
        return pattern

    def _factor_kkt(self, h: sp.csr_matrix, check: bool) -> _ScaledLU:
        """SuperLU of the augmented matrix, symmetrically equilibrated (Ruiz).

        Rows and columns are scaled alike to unit size (a few sweeps), which makes the
        pivots meaningful and leaves the solution the same.
        """
        pattern = self._pattern(h, exact=False)
        kkt = pattern.matrix(h)
        d, a, a_norm = _equilibrated(kkt)
        try:
            lu = pattern.factor(a)
        except RuntimeError:
            raise NotObservableError(self._null_nodes(kkt)) from None
        if check:
            piv = np.abs(lu.U.diagonal())
            if not piv.min() > _AUG_PIVOT_TOL * piv.max():
                nodes = self._null_nodes(kkt)
                if nodes:
                    raise NotObservableError(nodes)
        return _ScaledLU(lu, d, h.shape[0], self.n_state_full, a, a_norm)

    def _null_nodes(self, kkt: sp.csc_matrix) -> list[str]:
        """Nodes a (near-)null direction of the augmented matrix moves (inverse iteration)."""
        n = self.net.n
        off = kkt.shape[0] - self.n_state_full - self.n_cons
        d = np.abs(kkt.diagonal()).max() or 1.0
        shifted = (kkt + sp.diags(np.full(kkt.shape[0], 1e-11 * d))).tocsc()
        lu = spla.splu(shifted)
        rng = np.random.default_rng(0)
        z = rng.standard_normal((kkt.shape[0], 3))
        for _ in range(3):
            z = lu.solve(z)
            z /= np.abs(z).max(axis=0)
        resid = np.abs(kkt @ z).max(axis=0)
        z = z[:, resid < 1e-6]
        if not z.shape[1]:
            return []
        move = np.abs(z[off:off + 2 * n:2]) + np.abs(z[off + 1:off + 2 * n:2])
        big = move.max(axis=1)
        bad = np.flatnonzero(big > 1e-3 * big.max())
        return [self.feeder.nodes[i] for i in bad]

    # --- statistics -------------------------------------------------------------------------

    def _statistics(self, sol: _Solution, weight: np.ndarray) -> dict[str, Any]:
        n = self.net.n
        v = sol.u.view(complex)[:n].copy()
        thr = _chi2_threshold(sol.dof, self.options.chi2_confidence)
        out: dict[str, Any] = {"v": v, "svm": None, "sva": None, "lnr": None, "lnr_meas": -1,
                               "threshold": thr, "chi2_passed": bool(sol.objective <= thr)}
        if not self.options.covariance:
            return out
        lu = sol.factor
        reduced = None
        basis = self._kirchhoff_null
        if basis is not None:
            reduced = self._reduced_covariance(sol.h, basis)
            out["svm"], out["sva"] = self._node_sigmas(reduced, basis, v)
        omega_all = None
        if basis is None:
            selected = self._selected_covariance(sol.h, v)
            if selected is None:
                out["no_sigmas"] = ("the constrained augmented matrix they come from is "
                                    "singular: a Kirchhoff constraint depends on the others")
            else:
                out["svm"], out["sva"], omega_all = selected
        ok_rows = np.flatnonzero((weight > 0) & (self.row_meas >= 0))
        if len(ok_rows):
            if omega_all is not None:  # every row's, not only the largest residuals'
                top = ok_rows
                omega = omega_all[top]
            else:
                top = ok_rows[np.argsort(-np.abs(sol.r[ok_rows]))[:self._LNR_ROWS]]
                if reduced is not None:
                    hn, chol = reduced
                    y = sla.solve_triangular(chol, hn[top].T, lower=True, check_finite=False)
                    omega = 1.0 - np.einsum("ij,ij->j", y, y)
                else:
                    omega = lu.residual_variance(top)
            good = omega > self.options.omega_min
            if good.any():
                rn = np.where(good, np.abs(sol.r[top]) / np.sqrt(np.where(good, omega, 1.0)),
                              -1.0)
                i = int(np.argmax(rn))
                out["lnr"] = float(rn[i])
                out["lnr_meas"] = int(self.row_meas[top[i]])
        return out

    @cached_property
    def _kirchhoff_null(self) -> np.ndarray | None:
        """A basis of the states that keep Kirchhoff's law (real form, unit columns).

        None where it would hold more than ``_SPARSE_BASIS_MAX_ENTRIES`` numbers.

        The same for every snapshot of the estimator (its layout and feeder state), but
        an estimator is built per tap state, and taps move every few snapshots in the
        field. So the basis is the one Kirchhoff's law gives directly: the constrained
        nodes' voltages solved from the others' and the element currents,
        ``V_c = Y_cc^-1 (inc_c I - Y_co V_o)``, one sparse LU of ``Y_cc`` and a solve per
        free coordinate (≈2 ms on IEEE 123; the SVD of the constraints took 120 ms).
        Any basis gives the same covariance; a singular ``Y_cc`` takes the SVD.
        """
        net = self.net
        n, ne = net.n, net.ne
        cons = self.cons_nodes
        other = np.setdiff1d(np.arange(n), cons)
        if 4 * (n + ne) * (len(other) + ne) > _SPARSE_BASIS_MAX_ENTRIES:
            return None
        y_c = net.y[cons]
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error", spla.MatrixRankWarning)
                lu = spla.splu(y_c[:, cons].tocsc())
            dep = lu.solve(sp.hstack([-y_c[:, other], net.inc[cons]]).toarray()
                           .astype(complex))
        except (RuntimeError, spla.MatrixRankWarning):
            dep = None
        if dep is None or not np.isfinite(dep).all():
            if n > _SPARSE_SVD_MAX_NODES:
                return None
            return sla.null_space(self.c_real.toarray())
        nf = len(other) + ne
        basis = np.zeros((n + ne, nf), dtype=complex)
        basis[cons] = dep
        basis[other, np.arange(len(other))] = 1.0
        basis[n + np.arange(ne), len(other) + np.arange(ne)] = 1.0
        real = np.empty((2 * (n + ne), 2 * nf))
        real[0::2, 0::2] = basis.real
        real[0::2, 1::2] = -basis.imag
        real[1::2, 0::2] = basis.imag
        real[1::2, 1::2] = basis.real
        return real / np.linalg.norm(real, axis=0)

    def _selected_covariance(self, h: sp.csr_matrix, v: np.ndarray
                             ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """Node sigmas and row residual variances from the exact-constraint matrix.

        ``Cov(x)`` is minus the state block of ``M0^-1``, ``M0 = [[I, H, 0], [H^T, 0,
        C^T], [0, C, 0]]``, and its residual block is ``Omega = I - H Cov(x) H^T``:
        exact constraints, so nothing of the order of the Kirchhoff rows' weight cancels
        (as it does with ``-d^2 I``, see :meth:`_reduced_covariance`). Only each node's
        2 x 2 block and the residual diagonal are needed, which the selected inversion of
        ``M0``'s sparse LU gives (:func:`grid._wls_kernels.selected_inverse`) where the
        dense basis of :attr:`_kirchhoff_null` would not fit in memory. At the same
        solution both agree to 1e-3 relative or better on the IEEE 13-123 and European LV
        feeders. None where ``M0`` is singular.

        Returns:
            ``(sigma_vm_pu, sigma_va_deg, omega)``, ``omega`` per measurement row.
        """
        n, m = self.net.n, h.shape[0]
        pattern = self._pattern(h, exact=True)
        d, a, _norm = _equilibrated(pattern.matrix(h))
        try:
            lu = pattern.factor(a)
        except RuntimeError:
            return None
        elim = _Elimination.of(lu, a)  # the pivots differ from snapshot to snapshot
        z = elim.inverse(lu)
        re = m + 2 * np.arange(n)
        im = re + 1
        rows = np.arange(m)
        p, q = np.concatenate([re, im, re, rows]), np.concatenate([re, im, im, rows])
        inv = elim.entries(z, p, q) if z is not None else None
        if inv is None:
            return None
        inv = inv * d[p] * d[q]
        crr, cii, cri = -inv[:n], -inv[n:2 * n], -inv[2 * n:3 * n]
        if not (np.isfinite(inv).all() and crr.min() > 0.0 and cii.min() > 0.0):
            return None
        return (*polar_sigmas(v, crr, cii, cri), inv[3 * n:])

    @staticmethod
    def _reduced_covariance(h: sp.csr_matrix, basis: np.ndarray
                            ) -> tuple[np.ndarray, np.ndarray]:
        """The Jacobian on the Kirchhoff-keeping states and its gain's Cholesky factor.

        ``Cov(x) = N (N^T H^T H N)^-1 N^T`` for the basis ``N``. Taken from the augmented
        system instead, the covariance is the difference of two terms of the order of
        the Kirchhoff rows' weight (1e16 against 1), and came out with the wrong sign
        for a quarter of the IEEE 123 reference feeder's nodes.
        """
        hn = np.asarray(h @ basis)
        return hn, np.linalg.cholesky(hn.T @ hn)

    def _node_sigmas(self, reduced: tuple[np.ndarray, np.ndarray], basis: np.ndarray,
                     v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every node's magnitude and angle standard deviation from the reduced gain."""
        n = self.net.n
        _hn, chol = reduced
        nv = basis[:2 * n]
        y = sla.solve_triangular(chol, nv.T, lower=True, check_finite=False)
        yr, yi = y[:, 0::2], y[:, 1::2]
        return polar_sigmas(v, np.einsum("ij,ij->j", yr, yr), np.einsum("ij,ij->j", yi, yi),
                            np.einsum("ij,ij->j", yr, yi))

    def _structural_verdict(self, snap: _Snapshot, x0: np.ndarray, weight: np.ndarray
                            ) -> list[str]:
        """Not cached for the sparse formulation: each snapshot is examined."""
        return []


@dataclass(frozen=True, eq=False)
class _CooPattern:
    """The CSR form of a fixed list of (row, column) entries, duplicates summed.

    The sparse formulation's Jacobian has the same entries at every iteration and
    snapshot of an estimator (its layout and feeder state); only their values change.
    :meth:`csr` sums the values into the kept pattern (one ``bincount``) where SciPy's
    COO conversion would sort and sum them again.
    """

    rows: np.ndarray
    cols: np.ndarray
    slot: np.ndarray  # each entry's place in the CSR data
    indices: np.ndarray
    indptr: np.ndarray
    shape: tuple[int, int]

    @classmethod
    def of(cls, rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int]) -> _CooPattern:
        """The pattern of these entries."""
        lin = rows.astype(np.int64) * shape[1] + cols
        uniq, slot = np.unique(lin, return_inverse=True)
        counts = np.bincount(uniq // shape[1], minlength=shape[0])
        indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
        return cls(rows, cols, slot, (uniq % shape[1]).astype(np.int32), indptr, shape)

    def matches(self, rows: np.ndarray, cols: np.ndarray) -> bool:
        """Whether these are the pattern's entries, in its order."""
        return np.array_equal(rows, self.rows) and np.array_equal(cols, self.cols)

    def csr(self, values: np.ndarray) -> sp.csr_matrix:
        """The matrix of the entries with these values (duplicates summed).

        Every such matrix shares the pattern's index arrays: none may be changed in place.
        """
        data = np.bincount(self.slot, weights=values, minlength=self.indices.size)
        return sp.csr_matrix((data, self.indices, self.indptr), shape=self.shape)


@dataclass(eq=False)
class _AugmentedPattern:
    """The CSC pattern of ``[[I, H, 0], [H^T, 0, C^T], [0, C, -d^2 I]]`` for one ``H`` pattern.

    Each entry takes its value from ``H``'s data or from the constant blocks: one
    gather instead of SciPy's block assembly, which took 0.8 ms a factorization on the
    IEEE 123 reference feeder, 2.1 ms on IEEE 13 and 10.6 ms on IEEE 8500.
    """

    h_indptr: np.ndarray
    h_indices: np.ndarray
    src: np.ndarray  # per entry: its index in (H's data, then the constants)
    constants: np.ndarray
    indices: np.ndarray
    indptr: np.ndarray
    size: int
    order: _ColumnOrder | None = None  # SuperLU's column order, from the first factorization

    @classmethod
    def of(cls, h: sp.csr_matrix, c: sp.csr_matrix, d2: np.ndarray, exact_nodes: int = 0
           ) -> _AugmentedPattern:
        """The pattern for ``h``'s pattern and the constraint rows ``c``.

        ``d2`` is each constraint row's ``d^2`` (the block ``-diag(d2)``). With
        ``exact_nodes``, the matrix with exact constraints (a zero block, whatever
        ``d2``) whose pattern also holds, as zeros, the 2 x 2 state blocks of the first
        ``exact_nodes`` nodes' voltages: where
        :meth:`SparseWlsEstimator._selected_covariance` reads the inverse.
        """
        m, nx = h.shape
        nc = c.shape[0]
        nh, ncc = h.indices.size, c.indices.size
        hr = np.repeat(np.arange(m), np.diff(h.indptr))
        hc = h.indices.astype(np.int64)
        cr = np.repeat(np.arange(nc), np.diff(c.indptr))
        cc = c.indices.astype(np.int64)
        e, lam = np.arange(m), m + nx + np.arange(nc)
        re = m + 2 * np.arange(exact_nodes)
        im = re + 1
        rows = np.concatenate([e, hr, m + hc, m + cc, m + nx + cr, lam, re, im, re, im])
        cols = np.concatenate([e, m + hc, hr, m + nx + cr, m + cc, lam, re, im, im, re])
        zero = nh + m + ncc + nc  # the constant 0
        src = np.concatenate([nh + e, np.arange(nh), np.arange(nh), nh + m + np.arange(ncc),
                              nh + m + np.arange(ncc), nh + m + ncc + np.arange(nc),
                              np.full(4 * exact_nodes, zero)])
        lam = np.zeros(nc) if exact_nodes else -d2
        constants = np.concatenate([np.ones(m), c.data, lam, [0.0]])
        size = m + nx + nc
        order = np.lexsort((rows, cols))
        indptr = np.concatenate([[0], np.cumsum(np.bincount(cols, minlength=size))])
        return cls(h.indptr, h.indices, src[order], constants,
                   rows[order].astype(np.int32), indptr.astype(np.int32), size)

    def fits(self, h: sp.csr_matrix) -> bool:
        """Whether ``h`` has the pattern this was made for."""
        return ((h.indptr is self.h_indptr and h.indices is self.h_indices)
                or (np.array_equal(h.indptr, self.h_indptr)
                    and np.array_equal(h.indices, self.h_indices)))

    def matrix(self, h: sp.csr_matrix) -> sp.csc_matrix:
        """The augmented matrix of ``h``."""
        data = np.concatenate([h.data, self.constants])[self.src]
        return sp.csc_matrix((data, self.indices, self.indptr), shape=(self.size, self.size))

    def factor(self, a: sp.csc_matrix) -> Any:
        """SuperLU of ``a`` (of this pattern, scaled or not), in the kept column order.

        The first factorization finds the order (:class:`_ColumnOrder`), the later ones
        are given it.

        Raises:
            RuntimeError: ``a`` is singular.
        """
        with _c_stdout_to_stderr():
            if self.order is not None:
                return self.order.factor(a)
            lu = spla.splu(a)
        self.order = _ColumnOrder.of(lu.perm_c, a)
        return lu


@dataclass(frozen=True, eq=False)
class _Elimination:
    """The whole pattern of SuperLU's ``L`` and ``U`` for one pivot order, and ``S``.

    ``Pr A Pc = L U``; the pattern is the elimination's (:func:`grid._wls_kernels.
    symbolic_lu`), zeros included, which SuperLU's factors leave out and the selected
    inverse reads. ``S`` is the pattern of ``(L + U)^T`` (CSR), on which :meth:`inverse`
    gives ``Z = (L U)^-1``.
    """

    perm_r: np.ndarray
    perm_c: np.ndarray
    l_ptr: np.ndarray
    l_idx: np.ndarray
    u_ptr: np.ndarray
    u_idx: np.ndarray
    s_key: np.ndarray  # row * size + column, ascending
    s_ptr: np.ndarray
    s_idx: np.ndarray
    size: int

    @classmethod
    def of(cls, lu: Any, a: sp.csc_matrix) -> _Elimination:
        """The pattern of ``lu = splu(a)``."""
        size = a.shape[0]
        coo = a.tocoo()
        b = sp.csc_matrix((np.ones(coo.nnz), (lu.perm_r[coo.row], lu.perm_c[coo.col])),
                          shape=a.shape)
        b.sort_indices()
        l_ptr, l_idx, u_ptr, u_idx = _wls_kernels.symbolic_lu(b.indptr.astype(np.int64),
                                                              b.indices.astype(np.int64))
        # S's row i is U's column i (rows <= i), then L's (rows > i): sorted as they come
        u_len, l_len = np.diff(u_ptr), np.diff(l_ptr)
        s_ptr = np.concatenate([[0], np.cumsum(u_len + l_len)]).astype(np.int64)
        s_idx = np.empty(s_ptr[-1], np.int64)
        s_idx[np.arange(u_idx.size) - np.repeat(u_ptr[:-1] - s_ptr[:-1], u_len)] = u_idx
        s_idx[np.arange(l_idx.size) - np.repeat(l_ptr[:-1] - s_ptr[:-1] - u_len, l_len)] = l_idx
        s_key = np.repeat(np.arange(size, dtype=np.int64), u_len + l_len) * size + s_idx
        return cls(lu.perm_r.copy(), lu.perm_c.copy(), l_ptr, l_idx, u_ptr, u_idx, s_key,
                   s_ptr, s_idx, size)

    def inverse(self, lu: Any) -> np.ndarray | None:
        """``Z`` on ``S`` (``(A^-1)_pq = Z[perm_c[p], perm_r[q]]``); None if not closed."""
        placed = []
        for ptr, idx, factor, lower in ((self.l_ptr, self.l_idx, lu.L, True),
                                        (self.u_ptr, self.u_idx, lu.U, False)):
            f = sp.csc_matrix(factor)
            f.sort_indices()
            vals, ok = _wls_kernels.on_pattern(ptr, idx, f.indptr.astype(np.int64),
                                               f.indices.astype(np.int64), f.data, lower)
            if not ok:  # an entry outside the elimination's pattern: not in exact arithmetic
                return None
            placed.append(vals)
        l_val, u_val = placed
        u = sp.csc_matrix((u_val, self.u_idx, self.u_ptr), shape=(self.size, self.size)).tocsr()
        u.sort_indices()
        z, missing = _wls_kernels.selected_inverse(
            self.l_ptr, self.l_idx, l_val, u.indptr.astype(np.int64),
            u.indices.astype(np.int64), u.data, self.s_ptr, self.s_idx)
        return None if missing else z

    def entries(self, z: np.ndarray, p: np.ndarray, q: np.ndarray) -> np.ndarray | None:
        """``(A^-1)_pq`` for each pair, from :meth:`inverse`'s ``Z``; None off ``S``."""
        want = self.perm_c[p].astype(np.int64) * self.size + self.perm_r[q]
        pos = np.minimum(np.searchsorted(self.s_key, want), self.s_key.size - 1)
        if not np.array_equal(self.s_key[pos], want):
            return None
        return z[pos]


@dataclass(frozen=True, eq=False)
class _ColumnOrder:
    """A kept column order for SuperLU: a pattern's fill-reducing order, found once.

    SuperLU's COLAMD order (postordered) depends on the matrix's pattern alone: on every
    public test feeder each factorization of an estimator's augmented matrix got the same
    one. Given in advance (columns permuted, ``NATURAL``), the factorization is the same
    to the bit and skips the ordering: 15-25 % of its time (IEEE 8500: 76 against 59 ms).
    """

    perm_c: np.ndarray
    take: np.ndarray  # each entry of the permuted matrix: its place in the original's data
    indices: np.ndarray
    indptr: np.ndarray

    @classmethod
    def of(cls, perm_c: np.ndarray, a: sp.csc_matrix) -> _ColumnOrder:
        """The order ``perm_c`` (SuperLU's, of ``a``) for matrices of ``a``'s pattern."""
        perm_c = np.asarray(perm_c, dtype=np.int64)
        inv = np.argsort(perm_c)  # column k of the permuted matrix is a's column inv[k]
        starts, ends = a.indptr[inv], a.indptr[inv + 1]
        lengths = ends - starts
        take = np.repeat(starts - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths) \
            + np.arange(lengths.sum())
        indptr = np.concatenate([[0], np.cumsum(lengths)]).astype(a.indptr.dtype)
        return cls(perm_c, take, a.indices[take], indptr)

    def factor(self, a: sp.csc_matrix) -> _OrderedLU:
        """SuperLU of ``a`` (this order's pattern) with the columns in this order."""
        b = sp.csc_matrix((a.data[self.take], self.indices, self.indptr), shape=a.shape)
        return _OrderedLU(spla.splu(b, permc_spec="NATURAL"), self.perm_c)


class _OrderedLU:
    """SuperLU's object for ``A`` from the factorization of ``A``'s columns reordered.

    ``L`` and ``U`` are made when read, as SuperLU's own are: each is a copy of the
    factor out of SuperLU's storage (5 ms of IEEE 8500's), and only the start's pivot
    check and the selected inverse read them, not the Gauss-Newton steps' solves.
    """

    def __init__(self, lu: Any, order: np.ndarray) -> None:
        self._lu = lu
        self._order = order  # A's column j is the factored matrix's column order[j]
        self.perm_r = lu.perm_r
        self.perm_c = lu.perm_c[order]  # Pr A Pc = L U, as SuperLU's own

    @property
    def L(self) -> sp.csc_matrix:  # noqa: N802 (SuperLU's name)
        """The unit lower factor."""
        return self._lu.L

    @property
    def U(self) -> sp.csc_matrix:  # noqa: N802
        """The upper factor."""
        return self._lu.U

    def solve(self, b: np.ndarray) -> np.ndarray:
        """``A^-1 b``."""
        return self._lu.solve(b)[self._order]


def _equilibrated(m: sp.csc_matrix) -> tuple[np.ndarray, sp.csc_matrix, float]:
    """``d``, ``D M D`` and its infinity norm: rows and columns scaled alike (Ruiz)."""
    d, data, norm = _wls_kernels.ruiz_equilibrated(m.indptr, m.indices, m.data, 4)
    return d, sp.csc_matrix((data, m.indices, m.indptr), shape=m.shape), norm


class _ScaledLU:
    """Solves with the augmented matrix ``M`` from the LU of ``D M D``.

    ``M = [[I, H, 0], [H^T, 0, C^T], [0, C, 0]]`` over ``[e; dx; l]``: ``m`` residual
    rows, ``nx`` state entries, then the constraints.
    """

    def __init__(self, lu: Any, d: np.ndarray, m: int, nx: int, a: sp.csc_matrix,
                 a_norm: float) -> None:
        self.lu = lu
        self.d = d
        self.m = m
        self.nx = nx
        self.a = a
        self.a_norm = a_norm  # infinity norm of the equilibrated matrix

    def solve(self, b: np.ndarray, refine: int = 2) -> np.ndarray:
        """``M^-1 b`` (``b`` a vector or a matrix of columns), iteratively refined.

        At most ``refine`` refinements, and none once the solve is backward stable
        (``|r| <= _REFINE_BACKWARD * (|A| |y| + |b|)`` in the infinity norm, ``A`` the
        equilibrated matrix): there a refinement in working precision changes nothing.
        SuperLU's first solve is that on every public test feeder, and each refinement
        skipped saves a solve (10 ms of IEEE 8500's).
        """
        d = self.d if b.ndim == 1 else self.d[:, None]
        rhs = np.ascontiguousarray(d * b)
        y = self.lu.solve(rhs)
        for _ in range(refine):
            res = rhs - self.a @ y
            if (np.abs(res).max(initial=0.0) <= _REFINE_BACKWARD * (
                    self.a_norm * np.abs(y).max(initial=0.0) + np.abs(rhs).max(initial=0.0))):
                break
            y += self.lu.solve(np.ascontiguousarray(res))
        return d * y

    def step(self, r: np.ndarray, c_rhs: np.ndarray) -> np.ndarray:
        """The Gauss-Newton step: least squares ``H dx ~ r`` subject to ``C dx = c_rhs``."""
        b = np.zeros(len(self.d))
        b[:self.m] = r
        b[self.m + self.nx:] = c_rhs
        return self.solve(b)[self.m:self.m + self.nx]

    def gradient_step(self, g: np.ndarray, c_rhs: np.ndarray) -> np.ndarray:
        """The step ``H^T H dx = g`` subject to ``C dx = c_rhs``, ``H`` the factor's.

        For a gradient ``g = H'^T r`` of another point's Jacobian ``H'`` (a chord step):
        its fixed point is that of Gauss-Newton, where :meth:`step` would converge to the
        least squares of the kept Jacobian.
        """
        b = np.zeros(len(self.d))
        b[self.m:self.m + self.nx] = -g
        b[self.m + self.nx:] = c_rhs
        return self.solve(b)[self.m:self.m + self.nx]

    def covariance_columns(self, cols: np.ndarray) -> np.ndarray:
        """``Cov(x)[:, cols]`` (the state's covariance is minus M^-1's state block)."""
        b = np.zeros((len(self.d), len(cols)))
        b[self.m + cols, np.arange(len(cols))] = 1.0
        return -self.solve(b)[self.m:self.m + self.nx]

    def residual_variance(self, rows: np.ndarray) -> np.ndarray:
        """Diagonal of ``Omega = I - H Cov H^T`` (whitened) at ``rows``: M^-1's e block."""
        b = np.zeros((len(self.d), len(rows)))
        b[rows, np.arange(len(rows))] = 1.0
        return self.solve(b)[rows, np.arange(len(rows))]


def _real_sparse(a: sp.spmatrix) -> sp.csr_matrix:
    """Real-form rows of sparse complex-linear rows (see :func:`_real_rows`)."""
    a = a.tocoo()
    i, j, c = a.row, a.col, a.data
    rows = np.concatenate([2 * i, 2 * i, 2 * i + 1, 2 * i + 1])
    cols = np.concatenate([2 * j, 2 * j + 1, 2 * j, 2 * j + 1])
    vals = np.concatenate([c.real, -c.imag, c.imag, c.real])
    return sp.csr_matrix((vals, (rows, cols)), shape=(2 * a.shape[0], 2 * a.shape[1]))


def _has_stiff_branch(feeder: Feeder) -> bool:
    """Whether a series element's admittance exceeds ``_STIFF_PU`` p.u.

    A switch of a milliohm or a regulator of 0.001 % reactance: the reduced state's
    dense inverse loses its drop to round-off, the sparse augmented system does not. On
    the IEEE 123 reference feeder (milliohm switches; the admittance matrix's condition
    number 1.6e8) PMU 60 reads 1.8 mA on line L60, which feeds no load, and its angle
    sigma of 0.19 degrees asks for that line's voltage drop to some 1e-10 p.u.: from the
    dense inverse the noiseless estimate missed the truth by 6e-5 p.u., from the sparse
    system by 2e-7.
    """
    return bool(_stiff_branches(feeder))


_STIFF_BRANCHES: weakref.WeakKeyDictionary[Feeder, tuple[Any, ...]] = (
    weakref.WeakKeyDictionary())


def _stiff_branches(feeder: Feeder) -> tuple[Any, ...]:
    """The series elements whose admittance reaches ``_STIFF_PU`` p.u. (as imported)."""
    with _LOCK:
        got = _STIFF_BRANCHES.get(feeder)
    if got is not None:
        return got
    vb, ib = feeder.v_base_v, feeder.i_base_a
    out = []
    for br in feeder.branches:
        k = len(br.nodes1)
        if k and len(br.nodes2) == k:
            n1 = list(br.nodes1)
            y_pu = np.abs(br.yprim_s[:k, :k]) * vb[n1][None, :] / ib[n1][:, None]
            if y_pu.max() >= _STIFF_PU:
                out.append(br)
    with _LOCK:
        _STIFF_BRANCHES[feeder] = tuple(out)
    return tuple(out)


def make_estimator(feeder: Feeder, layout: Sequence[MeasurementLike],
                   options: WlsOptions | None = None, state: FeederState | None = None
                   ) -> WlsEstimator:
    """The estimator of a feeder and layout, in the formulation its size asks for.

    The reduced dense state up to ``_DENSE_NODES`` nodes, the sparse constrained one
    beyond (or as ``options.formulation`` says).
    """
    opts = options or WlsOptions()
    sparse = opts.formulation == "sparse" or (
        opts.formulation == "auto" and (feeder.n_nodes > _DENSE_NODES or bool(feeder.regulators)
                                        or _has_stiff_branch(feeder)))
    cls = SparseWlsEstimator if sparse else WlsEstimator
    return cls(feeder, layout, opts, state)


def polar_sigmas(v: np.ndarray, crr: np.ndarray, cii: np.ndarray, cri: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Each node's magnitude (p.u.) and angle (degrees) standard deviation.

    Args:
        v: the node voltages (complex, p.u.).
        crr: the variances of their real parts.
        cii: ... of their imaginary parts.
        cri: the covariances of the two.
    """
    vabs = np.maximum(np.abs(v), 1e-12)
    c, s = v.real / vabs, v.imag / vabs
    svm = np.sqrt(np.maximum(c * c * crr + 2 * c * s * cri + s * s * cii, 0.0))
    sva = np.degrees(np.sqrt(np.maximum(s * s * crr - 2 * c * s * cri + c * c * cii, 0.0))
                     / vabs)
    return svm, sva


def _diverged(it: int, step: float) -> ConvergenceError:
    return ConvergenceError(f"WLS diverged at iteration {it}: a node voltage moved "
                            f"{step:.3g} p.u.")


def _not_converged(opts: WlsOptions, step: float) -> ConvergenceError:
    return ConvergenceError(f"WLS did not converge in {opts.max_iterations} iterations (last "
                            f"update {step:.3g} p.u. > tolerance {opts.tolerance_pu:g} p.u.)")


@lru_cache(maxsize=4096)
def _chi2_threshold(dof: int, confidence: float) -> float:
    if dof <= 0:
        return math.inf
    return float(chi2.ppf(confidence, dof))


def layout_key(measurements: Sequence[Any]) -> LayoutKey:
    """What makes two snapshots share a measurement layout: ids, kinds and places (interned)."""
    if isinstance(measurements, MeasurementBlock):
        return measurements.layout.key
    return layout_key_of((m.id, m.kind, m.bus, m.phase, m.element) for m in measurements)


_ESTIMATORS = OwnerCache(_CACHE_SIZE)  # per feeder: the latest layouts' estimators


def estimator_for(feeder: Feeder, measurements: Sequence[Any],
                  options: WlsOptions | None = None) -> WlsEstimator:
    """The cached estimator of this feeder, measurement layout, options and state.

    The state (taps, capacitors, switches) is what the snapshot's discrete measurements
    report; a snapshot in a state seen before gets its estimator from the cache.

    Raises:
        InvalidMeasurement: measurements the estimator cannot place on the feeder.
    """
    opts = options or WlsOptions()
    state = feeder_state(feeder, measurements)
    return _ESTIMATORS.get(feeder, (layout_key(measurements), opts, state),
                           lambda: make_estimator(feeder, measurements, opts, state))


def forget_estimators(feeder: Feeder) -> None:
    """Drop the feeder's cached estimators: its next snapshot builds one, as in a new state."""
    _ESTIMATORS.forget(feeder)


def estimate_wls(feeder: Feeder, measurements: Sequence[Any], start: np.ndarray | None = None,
                 **options: Any) -> Estimate:
    """Estimate every node's voltage phasor of one snapshot by WLS.

    Args:
        feeder: the feeder.
        measurements: the snapshot, parsed (:func:`grid.measurements.parse_snapshot`).
        start: complex node voltages (p.u., feeder node order) to start from, e.g. P2N2's
            estimate; the feeder's no-load profile when None.
        **options: fields of :class:`WlsOptions`.

    Raises:
        NotObservableError: the snapshot does not determine every node (names them).
        ConvergenceError: Gauss-Newton did not converge.
        InvalidMeasurement: a measurement WLS cannot use.
    """
    return estimator_for(feeder, measurements, WlsOptions(**options)).estimate(measurements,
                                                                               start)


def estimate_wls_batch(feeder: Feeder, batch: Sequence[Sequence[Any]],
                       starts: Sequence[np.ndarray | None] | None = None, **options: Any
                       ) -> list[Estimate | NotObservableError | ConvergenceError]:
    """Estimate many snapshots; those sharing a measurement layout share one estimator.

    Returns:
        Each snapshot's estimate, or the NotObservableError / ConvergenceError that
        stopped it, in order.

    Raises:
        InvalidMeasurement: a snapshot holds a measurement WLS cannot use.
    """
    opts = WlsOptions(**options)
    starts = list(starts) if starts is not None else [None] * len(batch)
    out: list[Estimate | NotObservableError | ConvergenceError] = []
    for ms, st in zip(batch, starts, strict=True):
        try:
            out.append(estimator_for(feeder, ms, opts).estimate(ms, st))
        except (NotObservableError, ConvergenceError) as exc:
            out.append(exc)
    return out


_WARM = False


def warm_up(feeder: Feeder, plan: Any) -> None:
    """Estimate one made-up snapshot of a plan (the no-load profile, nominal loads).

    The structured gain's compiled kernels are loaded from their cache (compiled the
    first time, some seconds) here rather than on a service's first request. A snapshot
    that cannot be estimated (a plan WLS cannot observe) is no error here. Done once a
    process: the kernels are the same for every feeder.
    """
    global _WARM
    if _WARM:
        return
    _WARM = True
    ms = plan.measurements
    n_cur = 1 + max((m.truth_column for m in ms if m.kind == "current_phasor"), default=0)
    p_kw = np.array([[ld.kw for ld in feeder.loads]])
    q_kvar = np.array([[ld.kvar for ld in feeder.loads]])
    v = _network(feeder).v_flat[None, :]
    vals, sigs = plan.sample(v, np.ones((1, n_cur), dtype=complex), p_kw, q_kvar, None)
    snapshot = plan.to_measurements(vals[0], sigs[0])
    # as the service parses a snapshot: a block of its layout (the fused kernel's path)
    block = MeasurementLayout(snapshot).block(
        np.asarray([x for m in snapshot for x in m.values], dtype=float),
        np.asarray([x for m in snapshot for x in m.sigmas], dtype=float))
    with contextlib.suppress(NotObservableError, ConvergenceError, InvalidMeasurement):
        estimate_wls(feeder, block)

