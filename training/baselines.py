"""Baselines every neural estimator is scored against, on the same inputs and snapshots.

``mean``  the training mean of every node (ignores the measurements).
``ridge`` a linear least-squares map from the normalized input vector to every node's
          magnitude and angle, with a small ridge penalty.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class MeanBaseline:
    """Every node's training mean."""

    vm_pu: np.ndarray
    va_deg: np.ndarray

    @classmethod
    def fit(cls, vm_pu: np.ndarray, va_deg: np.ndarray) -> MeanBaseline:
        """Means of the training targets."""
        return cls(vm_pu.mean(axis=0), va_deg.mean(axis=0))

    def predict(self, xn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(vm_pu, va_deg) for normalized inputs (only their count matters)."""
        n = xn.shape[0]
        return np.tile(self.vm_pu, (n, 1)), np.tile(self.va_deg, (n, 1))


@dataclass
class RidgeBaseline:
    """Linear map from normalized inputs to magnitudes and angles."""

    weight: np.ndarray  # (inputs + 1, 2 * nodes), last row the intercept
    n_nodes: int

    @classmethod
    def fit(cls, xn: np.ndarray, vm_pu: np.ndarray, va_deg: np.ndarray,
            alpha: float = 1e-3) -> RidgeBaseline:
        """Least squares with penalty ``alpha * |W|^2`` (intercept not penalized)."""
        y = np.concatenate([vm_pu, va_deg], axis=1)
        w = solve_ridge(xn, y, alpha)
        return cls(w, vm_pu.shape[1])

    def predict(self, xn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(vm_pu, va_deg) of normalized inputs."""
        y = xn.astype(np.float64) @ self.weight[:-1] + self.weight[-1]
        return y[:, : self.n_nodes], y[:, self.n_nodes:]


def solve_ridge(x: np.ndarray, y: np.ndarray, alpha: float,
                mask: np.ndarray | None = None) -> np.ndarray:
    """Ridge regression with an unpenalized intercept, optionally masked per output.

    Args:
        x: (samples, inputs).
        y: (samples, outputs).
        alpha: penalty on the weights.
        mask: (outputs, inputs) bool; output ``j`` may only use inputs ``mask[j]``.
            Outputs with the same mask row are solved together.

    Returns:
        (inputs + 1, outputs): weights, the last row the intercept.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    xm, ym = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - xm, y - ym
    g = xc.T @ xc
    b = xc.T @ yc
    n_in, n_out = x.shape[1], y.shape[1]
    w = np.zeros((n_in, n_out))
    if mask is None:
        w = np.linalg.solve(g + alpha * np.eye(n_in), b)
    else:
        rows: dict[bytes, list[int]] = {}
        for j in range(n_out):
            rows.setdefault(np.packbits(mask[j]).tobytes(), []).append(j)
        for js in rows.values():
            s = np.flatnonzero(mask[js[0]])
            if s.size:
                w[np.ix_(s, js)] = np.linalg.solve(g[np.ix_(s, s)] + alpha * np.eye(s.size),
                                                   b[np.ix_(s, js)])
    intercept = ym - xm @ w
    return np.vstack([w, intercept[None, :]])
