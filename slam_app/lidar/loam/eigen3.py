"""Eigen-decomposition of many symmetric 3x3 matrices in closed form (the neighbourhood
covariances of LOAM's registration): the trigonometric solution of the characteristic cubic for
the eigenvalues, cross products of the rows of ``A - lambda I`` for the eigenvectors. Vectorised
over the batch; several times faster than ``numpy.linalg.eigh`` on (m, 3, 3), which loops in C
over tiny LAPACK calls.
"""

from __future__ import annotations

import numpy as np


def symmetric_eigenvalues(A: np.ndarray) -> np.ndarray:
    """Eigenvalues (m, 3), ascending, of the symmetric matrices ``A`` (m, 3, 3). Near a
    repeated eigenvalue the cubic's solution keeps about half the digits (relative error ~1e-8
    of the largest), far below what LOAM's line / plane tests look at."""
    a00, a11, a22 = A[:, 0, 0], A[:, 1, 1], A[:, 2, 2]
    a01, a02, a12 = A[:, 0, 1], A[:, 0, 2], A[:, 1, 2]
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    p = np.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * p1) / 6.0)
    inverse_p = 1.0 / np.where(p > 0, p, 1.0)
    # det(B) / 2 = cos(3 phi) with B = (A - qI) / p (scaled first: p^3 can underflow)
    c00, c11, c22 = b00 * inverse_p, b11 * inverse_p, b22 * inverse_p
    c01, c02, c12 = a01 * inverse_p, a02 * inverse_p, a12 * inverse_p
    det = c00 * (c11 * c22 - c12 * c12) - c01 * (c01 * c22 - c12 * c02) + c02 * (c01 * c12 - c11 * c02)
    r = np.clip(det / 2.0, -1.0, 1.0)
    phi = np.arccos(r) / 3.0
    largest = q + 2.0 * p * np.cos(phi)
    smallest = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    middle = 3.0 * q - largest - smallest
    return np.stack([smallest, middle, largest], axis=1)


def eigenvector(A: np.ndarray, value: np.ndarray) -> np.ndarray:
    """Unit eigenvectors (m, 3) of ``A`` (m, 3, 3) for the eigenvalues ``value`` (m,): the longest
    cross product of two rows of ``A - value I``, exact for a simple eigenvalue. For a doubly
    repeated one (a collinear neighbourhood's two zero eigenvalues) those products are rounding
    noise: any vector perpendicular to the third, simple eigenvalue's eigenvector is then one, and
    that is what comes back (a matrix of one triple eigenvalue gives a unit axis)."""
    scale = np.max(np.abs(A), axis=(1, 2))
    scale = np.where(scale > 0, scale, 1.0)  # at unit scale the products cannot underflow
    vector, length = _longest_row_cross(A, value, scale)
    repeated = length <= 1e-8
    if np.any(repeated):
        B, own = A[repeated], value[repeated]
        values = symmetric_eigenvalues(B)
        far = np.where(np.abs(values[:, 0] - own) > np.abs(values[:, 2] - own),
                       values[:, 0], values[:, 2])  # the eigenvalue that is not repeated
        simple, simple_length = _longest_row_cross(B, far, scale[repeated])
        simple = simple / np.where(simple_length > 0, simple_length, 1.0)[:, None]
        axis = np.eye(3)[np.argmin(np.abs(simple), axis=1)]  # the axis least along it
        perpendicular = np.cross(simple, axis)
        perpendicular_length = np.linalg.norm(perpendicular, axis=1)
        vector[repeated] = perpendicular
        length[repeated] = perpendicular_length
    degenerate = length <= 1e-150
    vector[degenerate] = (1.0, 0.0, 0.0)
    length[degenerate] = 1.0
    return vector / length[:, None]


def _longest_row_cross(A: np.ndarray, value: np.ndarray, scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The longest cross product of two rows of ``(A - value I) / scale`` and its length."""
    inverse = 1.0 / scale
    m00, m11, m22 = (A[:, 0, 0] - value) * inverse, (A[:, 1, 1] - value) * inverse, (A[:, 2, 2] - value) * inverse
    m01, m02, m12 = A[:, 0, 1] * inverse, A[:, 0, 2] * inverse, A[:, 1, 2] * inverse
    # the rows (m00, m01, m02), (m01, m11, m12), (m02, m12, m22) crossed pairwise
    candidates = np.stack([
        np.stack([m01 * m12 - m02 * m11, m02 * m01 - m00 * m12, m00 * m11 - m01 * m01], axis=1),
        np.stack([m01 * m22 - m02 * m12, m02 * m02 - m00 * m22, m00 * m12 - m01 * m02], axis=1),
        np.stack([m11 * m22 - m12 * m12, m12 * m02 - m01 * m22, m01 * m12 - m11 * m02], axis=1),
    ], axis=1)  # (m, 3 candidates, 3)
    norms = np.einsum("mci,mci->mc", candidates, candidates)
    best = np.argmax(norms, axis=1)
    rows = np.arange(len(A))
    return candidates[rows, best], np.sqrt(norms[rows, best])
