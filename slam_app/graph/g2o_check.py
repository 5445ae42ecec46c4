"""A g2o pose-graph file checked whole before gtsam reads it: gtsam's reader stops at the first
line it cannot parse and returns the part before it, which would be optimised as if it were
the whole graph. Every problem is reported as ``file:line: what``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slam_app.errors import InputError

# tag -> (dimension, ids, numbers after the ids: measurement + upper-triangular information)
LAYOUTS = {
    "VERTEX_SE3:QUAT": (3, 1, 7),
    "EDGE_SE3:QUAT": (3, 2, 7 + 21),
    "VERTEX_SE2": (2, 1, 3),
    "EDGE_SE2": (2, 2, 3 + 6),
}
IGNORED = ("FIX",)  # gtsam reads and ignores these


@dataclass(frozen=True)
class G2oSummary:
    """``pose_lines``: the file's vertex and edge lines alone (gtsam's 2D reader stops at a
    comment or FIX line, so it reads these)."""

    is3d: bool
    vertices: int
    edges: int
    pose_lines: tuple[str, ...] = ()
    cross_terms_dropped: int = 0  # edges whose translation-rotation terms were not zero (``blocks``)


def _information(values: np.ndarray, size: int) -> np.ndarray:
    matrix = np.zeros((size, size))
    matrix[np.triu_indices(size)] = values
    return matrix + np.triu(matrix, 1).T


def _without_cross_terms(information: np.ndarray, size: int) -> np.ndarray:
    """The translation and rotation blocks alone (g2o order: translation first)."""
    t = 3 if size == 6 else 2
    blocks = information.copy()
    blocks[:t, t:] = 0.0
    blocks[t:, :t] = 0.0
    return blocks


def _information_text(information: np.ndarray) -> list[str]:
    return [repr(float(v)) for v in information[np.triu_indices(information.shape[0])]]


def check_g2o(path: str | Path, information: str = "full") -> G2oSummary:
    """Read ``path`` line by line; raise InputError naming ``file:line`` for a malformed line, a
    number that is NaN / Inf, a zero quaternion, an information matrix that is not positive
    definite, an edge to a vertex the file does not list, a file mixing 2D and 3D, or a file
    with no pose-graph line at all. With ``information="blocks"`` each edge's translation and
    rotation blocks are used alone (the cross terms dropped from its pose line), and those must
    be positive definite."""
    path = Path(path)
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise InputError(path, "not a text file (a g2o pose graph is text)") from None
    except OSError as exc:
        raise InputError(path, f"cannot read: {exc.strerror}") from None
    dimension = None
    vertices: set[int] = set()
    edges: list[tuple[int, int, int]] = []  # (line, i, j)
    pose_lines: list[str] = []
    cross_terms_dropped = 0
    for line_no, line in enumerate(text.splitlines(), start=1):
        tokens = line.split()
        if not tokens or tokens[0].startswith("#") or tokens[0] in IGNORED:
            continue
        where = f"{path}:{line_no}"
        tag = tokens[0]
        if tag not in LAYOUTS:
            raise InputError(where, f"unsupported g2o line {tag!r} (supported: {', '.join(LAYOUTS)})")
        dim, n_ids, n_numbers = LAYOUTS[tag]
        if dimension is None:
            dimension = dim
        elif dim != dimension:
            raise InputError(where, f"{tag} in a {dimension}D file: a file mixes 2D and 3D pose lines")
        if len(tokens) != 1 + n_ids + n_numbers:
            raise InputError(where, f"{tag} needs {n_ids} ids and {n_numbers} numbers, got {len(tokens) - 1} values")
        try:
            ids = [int(t) for t in tokens[1:1 + n_ids]]
            numbers = np.array([float(t) for t in tokens[1 + n_ids:]])
        except ValueError:
            raise InputError(where, f"{tag}: ids must be integers and the rest numbers") from None
        if not np.isfinite(numbers).all():
            raise InputError(where, f"{tag}: a value is NaN or Inf")
        if dim == 3 and np.linalg.norm(numbers[3:7]) < 1e-9:
            raise InputError(where, f"{tag}: the quaternion is zero")
        pose_lines.append(line)
        if tag.startswith("VERTEX"):
            vertices.add(ids[0])
            continue
        size = 6 if dim == 3 else 3
        count = size * (size + 1) // 2
        matrix = _information(numbers[-count:], size)
        if information == "blocks":
            blocks = _without_cross_terms(matrix, size)
            if not np.array_equal(blocks, matrix):
                cross_terms_dropped += 1
                pose_lines[-1] = " ".join(tokens[:len(tokens) - count] + _information_text(blocks))
            matrix = blocks
        if np.linalg.eigvalsh(matrix).min() <= 0:
            hint = ""
            if information == "full" and np.linalg.eigvalsh(_without_cross_terms(matrix, size)).min() > 0:
                hint = " (its translation and rotation blocks are: --information blocks uses those alone)"
            raise InputError(where, f"{tag} {ids[0]}-{ids[1]}: the information matrix is not positive definite{hint}")
        edges.append((line_no, ids[0], ids[1]))
    if dimension is None:
        raise InputError(path, "no VERTEX_SE3/EDGE_SE3 or VERTEX_SE2/EDGE_SE2 lines: not a g2o pose graph")
    if vertices:
        for line_no, i, j in edges:
            missing = [v for v in (i, j) if v not in vertices]
            if missing:
                raise InputError(f"{path}:{line_no}", f"edge {i}-{j} refers to vertex {missing[0]}, which the file "
                                                      "does not list")
    return G2oSummary(dimension == 3, len(vertices), len(edges), tuple(pose_lines), cross_terms_dropped)
