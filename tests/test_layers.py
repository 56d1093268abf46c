"""The import contracts (pyproject.toml, `[tool.importlinter]`, docs/architecture.md): layers run one way, cli ->
train -> {eval, bench} -> pose -> sfm -> {nets, data} -> ops, siblings apart; torch and kornia only in bench/,
no flax in ops/, pycolmap only where COLMAP is talked to. Checked by import-linter on the package as it is
installed, and each contract shown live: a forbidden import planted in a copy breaks exactly it.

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
LAYERS = ("ops", "nets", "data", "sfm", "pose", "eval", "bench", "train", "cli")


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
    assert "4 kept, 0 broken" in out.stdout, out.stdout


@pytest.mark.parametrize("module, line, contract, chain", [
    ("eval/_upward.py", "from onepose_jax.train import loop", "layers", "onepose_jax.eval._upward -> onepose_jax.train.loop"),
    ("pose/_upward.py", "from onepose_jax.eval import metrics", "layers",
     "onepose_jax.pose._upward -> onepose_jax.eval.metrics"),
    ("eval/_sibling.py", "from onepose_jax.bench import runner", "layers",
     "onepose_jax.eval._sibling -> onepose_jax.bench.runner"),
    ("pose/_torch.py", "import torch", "torch and kornia only in bench", "onepose_jax.pose._torch -> torch"),
    ("cli/_kornia.py", "import kornia", "torch and kornia only in bench", "onepose_jax.cli._kornia -> kornia"),
    ("ops/_flax.py", "from flax import nnx", "no flax in ops", "onepose_jax.ops._flax -> flax"),
    ("pose/_colmap.py", "import pycolmap", "pycolmap only in the modules that talk to COLMAP",
     "onepose_jax.pose._colmap -> pycolmap"),
])
def test_each_contract_catches_its_import(tmp_path, module, line, contract, chain):
    """The checks are live: one planted import breaks the contract it belongs to (and that one only)."""
    root = _installed_layout(tmp_path)
    (root / "onepose_jax" / module).write_text(f"{line}  # noqa\n")
    out = _lint(root)
    assert out.returncode != 0 and chain in out.stdout, out.stdout
    broken = [line for line in out.stdout.splitlines() if " BROKEN" in line]
    assert "3 kept, 1 broken" in out.stdout and len(broken) == 1 and broken[0].startswith(contract), out.stdout
