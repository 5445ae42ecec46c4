"""Eigen-decomposition of many symmetric 3x3 matrices in closed form (the neighbourhood
covariances of LOAM's registration): the trigonometric solution of the characteristic cubic for
the eigenvalues, cross products of the rows of ``A - lambda I`` for the eigenvectors. Vectorised
over the batch; several times faster than ``numpy.linalg.eigh`` on (m, 3, 3), which loops in C
over tiny LAPACK calls.
"""

from __future__ import annotations

import numpy as np


def symmetric_eigenvalues(A: np.ndarray) -> np.ndarray:
    """Eigenvalues (m, 3), ascending, of the symmetric matrices ``A`` (m, 3, 3)."""
    a00, a11, a22 = A[:, 0, 0], A[:, 1, 1], A[:, 2, 2]
    a01, a02, a12 = A[:, 0, 1], A[:, 0, 2], A[:, 1, 2]
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    p = np.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * p1) / 6.0)
    safe_p = np.where(p > 0, p, 1.0)
    # det((A - qI) / p) / 2 = cos(3 phi)
    det = (b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02))
    r = np.clip(det / (2.0 * safe_p**3), -1.0, 1.0)
    phi = np.arccos(r) / 3.0
    largest = q + 2.0 * p * np.cos(phi)
    smallest = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    middle = 3.0 * q - largest - smallest
    return np.stack([smallest, middle, largest], axis=1)


def eigenvector(A: np.ndarray, value: np.ndarray) -> np.ndarray:
    """Unit eigenvectors (m, 3) of ``A`` (m, 3, 3) for the eigenvalues ``value`` (m,): the longest
    cross product of two rows of ``A - value I`` (exact for a simple eigenvalue; for a repeated
    one any vector of its eigenspace is as good, and a degenerate row set gives a unit axis)."""
    m00, m11, m22 = A[:, 0, 0] - value, A[:, 1, 1] - value, A[:, 2, 2] - value
    m01, m02, m12 = A[:, 0, 1], A[:, 0, 2], A[:, 1, 2]
    # the rows (m00, m01, m02), (m01, m11, m12), (m02, m12, m22) crossed pairwise
    candidates = np.stack([
        np.stack([m01 * m12 - m02 * m11, m02 * m01 - m00 * m12, m00 * m11 - m01 * m01], axis=1),
        np.stack([m01 * m22 - m02 * m12, m02 * m02 - m00 * m22, m00 * m12 - m01 * m02], axis=1),
        np.stack([m11 * m22 - m12 * m12, m12 * m02 - m01 * m22, m01 * m12 - m11 * m02], axis=1),
    ], axis=1)  # (m, 3 candidates, 3)
    norms = np.einsum("mci,mci->mc", candidates, candidates)
    best = np.argmax(norms, axis=1)
    rows = np.arange(len(A))
    vector = candidates[rows, best]
    length = np.sqrt(norms[rows, best])
    degenerate = length <= 1e-30
    vector[degenerate] = (1.0, 0.0, 0.0)
    length[degenerate] = 1.0
    return vector / length[:, None]
