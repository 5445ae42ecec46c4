"""PNG plots of trajectory errors (matplotlib, no display needed)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def plot_top_view(path: Path, estimate: np.ndarray, reference: np.ndarray, errors: np.ndarray, title: str) -> None:
    """x-y view: the reference in grey, the aligned estimate coloured by position error (m)."""
    fig, ax = plt.subplots(figsize=(7, 6), dpi=110)
    ax.plot(reference[:, 0], reference[:, 1], color="0.6", lw=1.5, label="reference")
    points = ax.scatter(estimate[:, 0], estimate[:, 1], c=errors, s=6, cmap="viridis", label="estimate")
    fig.colorbar(points, ax=ax, label="ATE (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title)
    ax.legend(loc="best")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_error_over_distance(path: Path, reference: np.ndarray, errors: np.ndarray, title: str) -> None:
    """ATE against distance travelled along the reference."""
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(reference, axis=0), axis=1))])
    fig, ax = plt.subplots(figsize=(8, 3.5), dpi=110)
    ax.plot(along, errors, lw=1.2)
    ax.set_xlabel("distance along reference (m)")
    ax.set_ylabel("ATE (m)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
