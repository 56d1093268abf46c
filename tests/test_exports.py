"""Package `__init__` files: each re-exports its public names explicitly, lazily, from one home each."""

import importlib
import subprocess
import sys

import pytest

PACKAGES = ("ops", "nets", "data", "sfm", "pose", "eval", "bench", "train")


@pytest.mark.parametrize("package", PACKAGES)
def test_every_public_name_resolves_to_its_home(package):
    pkg = importlib.import_module(f"onepose_jax.{package}")
    assert pkg.__all__ and sorted(pkg.__all__) == pkg.__all__ == dir(pkg)
    for name in pkg.__all__:
        obj = getattr(pkg, name)
        home = getattr(obj, "__module__", None)
        if home is not None and callable(obj):
            assert home.startswith(f"onepose_jax.{package}."), (name, home)
    with pytest.raises(AttributeError, match="has no attribute 'nosuch'"):
        pkg.nosuch  # noqa: B018


def test_importing_packages_and_the_file_plumbing_does_not_import_jax():
    code = ("import sys; import onepose_jax.ops, onepose_jax.nets, onepose_jax.data, onepose_jax.sfm; "
            "import onepose_jax.ops.files; print('jax' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "False", out.stdout + out.stderr
