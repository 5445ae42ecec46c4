"""The layer contract in pyproject.toml (import-linter) holds for the package, and breaks when a
low layer imports a higher one."""

import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _lint(package_parent: Path) -> subprocess.CompletedProcess:
    lint_imports = Path(sys.executable).parent / "lint-imports"
    return subprocess.run([str(lint_imports), "--no-cache", "--config", str(REPO / "pyproject.toml")],
                          capture_output=True, text=True, cwd=package_parent,
                          env={"PYTHONPATH": str(package_parent), "PATH": ""}, timeout=120)


def test_the_package_keeps_its_layers():
    result = _lint(REPO)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "Contracts: 2 kept, 0 broken." in result.stdout


def test_a_forbidden_import_breaks_the_contract(tmp_path):
    shutil.copytree(REPO / "slam_app", tmp_path / "slam_app", ignore=shutil.ignore_patterns("__pycache__"))
    io = tmp_path / "slam_app" / "graph" / "io.py"
    io.write_text(io.read_text() + "\nimport slam_app.pipelines.lidar  # the graph reaching up to a driver\n")
    result = _lint(tmp_path)
    assert result.returncode != 0
    assert "BROKEN" in result.stdout
