"""`slam-app optimize` reads a g2o file whole or refuses it with ``file:line`` and exit 2: no
partial graph is ever optimised (gtsam's reader stops silently at the first bad line)."""

import numpy as np
import pytest

from slam_app.errors import InputError
from slam_app.graph.g2o_check import check_g2o
from slam_app.graph.io import format_g2o
from slam_app.graph.pose_graph import Edge
from tests.helpers import run_cli


def _square_loop(tmp_path):
    """Four poses on a square, four edges (the last closes the loop): a valid 3D file."""
    poses = {}
    for k in range(4):
        T = np.eye(4)
        T[:2, 3] = [[0, 0], [1, 0], [1, 1], [0, 1]][k]
        poses[k] = T
    edges = [Edge(k, (k + 1) % 4, "odometry", np.linalg.inv(poses[k]) @ poses[(k + 1) % 4], np.eye(6) * 100)
             for k in range(4)]
    path = tmp_path / "square.g2o"
    path.write_text(format_g2o(poses, edges))
    return path


def _with_line(path, line_no: int, edit) -> None:
    lines = path.read_text().splitlines()
    lines[line_no - 1] = edit(lines[line_no - 1])
    path.write_text("\n".join(lines) + "\n")


def _replace_value(index: int, value: str):
    def edit(line: str) -> str:
        tokens = line.split()
        tokens[index] = value
        return " ".join(tokens)
    return edit


def test_a_valid_file_passes_whole(tmp_path):
    summary = check_g2o(_square_loop(tmp_path))
    assert (summary.is3d, summary.vertices, summary.edges) == (True, 4, 4)


@pytest.mark.parametrize("line_no, edit, message", [
    (6, _replace_value(10, "nan"), ":6: EDGE_SE3:QUAT: a value is NaN or Inf"),
    (7, _replace_value(3, "inf"), ":7: EDGE_SE3:QUAT: a value is NaN or Inf"),
    (5, lambda line: " ".join(line.split()[:20]), ":5: EDGE_SE3:QUAT needs 2 ids and 28 numbers, got 19 values"),
    (2, lambda line: "VERTEX_SE3:QUAT 1 1 0 0 0 0 0 0", ":2: VERTEX_SE3:QUAT: the quaternion is zero"),
    (8, _replace_value(10, "-100"), ":8: EDGE_SE3:QUAT 3-0: the information matrix is not positive definite"),
    (8, _replace_value(2, "9"), ":8: edge 3-9 refers to vertex 9, which the file does not list"),
    (3, lambda line: "EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1", ":3: EDGE_SE2 in a 3D file: a file mixes 2D and 3D"),
    (4, lambda line: "EDGE_SE3_PRIOR 1 2 3", ":4: unsupported g2o line 'EDGE_SE3_PRIOR'"),
])
def test_a_bad_line_is_refused_with_its_place(tmp_path, line_no, edit, message):
    path = _square_loop(tmp_path)
    _with_line(path, line_no, edit)
    with pytest.raises(InputError, match=message.replace("(", r"\(").replace(")", r"\)")):
        check_g2o(path)
    out = tmp_path / "out.g2o"
    result = run_cli("optimize", path, "--out", out)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and message in result.stderr
    assert not out.exists()


def test_a_binary_file_is_refused(tmp_path):
    path = tmp_path / "graph.g2o"
    path.write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff\xfe")
    with pytest.raises(InputError, match="not a text file"):
        check_g2o(path)


def test_a_2d_file_with_fix_and_comment_lines_is_read_whole(tmp_path):
    from slam_app.graph.optimize import load_g2o

    path = tmp_path / "saved_2d.g2o"
    path.write_text("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nVERTEX_SE2 2 2 0 0\nFIX 0\n# edges\n"
                    "EDGE_SE2 0 1 1 0 0 100 0 0 100 0 100\nEDGE_SE2 1 2 1 0 0 100 0 0 100 0 100\n")
    graph, initial, is3d = load_g2o(path)
    assert (graph.size(), initial.size(), is3d) == (2, 3, False)


def test_cross_terms_that_break_the_information_are_refused_or_dropped_on_request(tmp_path):
    """SE-Sync's cubicle has 5021 edges whose translation-rotation terms make the information
    indefinite while its translation and rotation blocks are fine: refused as written, read
    without those terms with ``--information blocks`` (SE-Sync's own reading)."""
    path = _square_loop(tmp_path)
    _with_line(path, 6, _replace_value(22, "1000"))  # I[2, 3] = 1000 beside I[2, 2] = I[3, 3] = 100
    with pytest.raises(InputError, match=r":6: EDGE_SE3:QUAT 1-2: the information matrix is not positive definite "
                                         r"\(its translation and rotation blocks are: --information blocks"):
        check_g2o(path)
    summary = check_g2o(path, "blocks")
    assert summary.cross_terms_dropped == 1 and summary.edges == 4
    assert float(summary.pose_lines[5].split()[22]) == 0.0
    out = tmp_path / "out.g2o"
    result = run_cli("optimize", path, "--out", out, "--information", "blocks")
    assert result.returncode == 0, result.stderr
    assert "1 of 4 edges had translation-rotation terms" in result.stderr and out.is_file()
