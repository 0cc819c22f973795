"""The controller's linear model of the DDMR velocity dynamics (paper eq. 2.4, 2.5).

    d(v, w)/dt = K_A (v, w) + K_B (tau_L, tau_R) + Delta

with d = L / 2 (docs/model.md errata 2) and K_A negative (errata 1: friction
decelerates). Matrices are plain 2x2 tuples of Python floats: the inner loop
works on 2-vectors, where plain floats are faster than numpy and their
arithmetic is bit-reproducible.
"""
from __future__ import annotations

import math

Mat2 = tuple[tuple[float, float], tuple[float, float]]


def plant_matrices(m: float, J_z: float, I_w: float, r: float, L: float,
                   c_r: float, c_w: float) -> tuple[Mat2, Mat2]:
    """K_A, K_B of eq. 2.5 with the errata of docs/model.md applied."""
    d = L / 2.0
    m_eff = m + 2.0 * I_w / r**2
    J_eff = J_z + 2.0 * I_w * d**2 / r**2
    K_A = ((-c_r / m_eff, 0.0), (0.0, -c_w / J_eff))  # errata 1: negative
    b_v = 1.0 / (r * m_eff)
    b_w = d / (r * J_eff)  # errata 2: r J_eff in the denominator
    K_B = ((b_v, b_v), (-b_w, b_w))
    return K_A, K_B


def scale(M: Mat2, k: float) -> Mat2:
    return ((k * M[0][0], k * M[0][1]), (k * M[1][0], k * M[1][1]))


def det(M: Mat2) -> float:
    return M[0][0] * M[1][1] - M[0][1] * M[1][0]


def inverse(M: Mat2) -> Mat2:
    """Explicit 2x2 inverse (caller checks the determinant)."""
    dt = det(M)
    return ((M[1][1] / dt, -M[0][1] / dt), (-M[1][0] / dt, M[0][0] / dt))


def matvec(M: Mat2, x0: float, x1: float) -> tuple[float, float]:
    return (M[0][0] * x0 + M[0][1] * x1, M[1][0] * x0 + M[1][1] * x1)


def frobenius_sq(A: Mat2, B: Mat2) -> float:
    """tr((A - B)(A - B)^T), the trace terms of the Lyapunov function eq. 5.1."""
    return sum((A[i][j] - B[i][j]) ** 2 for i in range(2) for j in range(2))


def is_finite(M: Mat2) -> bool:
    return all(math.isfinite(M[i][j]) for i in range(2) for j in range(2))
