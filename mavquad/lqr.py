"""Linear-quadratic regulators: continuous (the paper's eq. 22-24) and discrete gains."""

from __future__ import annotations

import numpy as np
from scipy.linalg import solve_continuous_are, solve_discrete_are


def lqr(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray):
    """Continuous LQR: K = R⁻¹ Bᵀ S with S A + Aᵀ S - S B R⁻¹ Bᵀ S + Q = 0; returns (K, S).

    The control u = -K (x - x_d) minimizes ∫ (x - x_d)ᵀ Q (x - x_d) + uᵀ R u dt.
    """
    s = solve_continuous_are(a, b, q, r)
    return np.linalg.solve(r, b.T @ s), s


def dlqr(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray):
    """Discrete LQR: K = (R + Bᵀ P B)⁻¹ Bᵀ P A with P the discrete Riccati solution; (K, P)."""
    p = solve_discrete_are(a, b, q, r)
    return np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a), p
