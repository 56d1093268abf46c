"""The import contract: layers run one way, cli -> train -> eval -> sfm -> {nets, data} -> ops (pyproject.toml,
`[tool.importlinter]`), checked by import-linter on the package as it is installed.

The editable install maps each top-level folder to `onepose_jax.<folder>` through an import hook that
import-linter's graph builder cannot walk, so the check runs on a copy of the sources laid out as the installed
package (`onepose_jax/<layer>/...`); the copy is exact, so a forbidden import in the tree fails here.
"""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LAYERS = ("ops", "nets", "data", "sfm", "eval", "train", "cli")


def _installed_layout(root: Path) -> Path:
    pkg = root / "onepose_jax"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    for layer in LAYERS:
        shutil.copytree(REPO / layer, pkg / layer, ignore=shutil.ignore_patterns("__pycache__", "weights",
                                                                               "bundled", "assets"))
    return root


def _lint(root: Path) -> subprocess.CompletedProcess:
    lint = shutil.which("lint-imports", path=str(Path(sys.executable).parent))
    if lint is None:
        pytest.fail("lint-imports not found: install the dev extra (pip install -e '.[dev]')")
    env = {"PYTHONPATH": str(root), "PATH": str(Path(sys.executable).parent)}
    return subprocess.run([lint, "--config", str(REPO / "pyproject.toml"), "--no-cache"], cwd=root, env=env,
                          capture_output=True, text=True, timeout=120)


def test_imports_run_one_way(tmp_path):
    out = _lint(_installed_layout(tmp_path))
    assert out.returncode == 0, out.stdout + out.stderr
    assert "1 kept, 0 broken" in out.stdout, out.stdout


def test_the_contract_catches_an_upward_import(tmp_path):
    """The check is live: an eval -> train import (the kind of cycle the layers forbid) breaks it."""
    root = _installed_layout(tmp_path)
    (root / "onepose_jax" / "eval" / "_upward.py").write_text("from onepose_jax.train import loop  # noqa\n")
    out = _lint(root)
    assert out.returncode != 0 and "onepose_jax.eval._upward -> onepose_jax.train.loop" in out.stdout, out.stdout
