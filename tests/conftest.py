"""Test-wide settings: float32 at highest matmul precision, where the parity fixtures live, a shared rendered capture."""

import os
from pathlib import Path

import jax
import pytest

# Parity tolerances are float32 at full precision on both sides (README, "Parity").
jax.config.update("jax_default_matmul_precision", "highest")

REPO = Path(__file__).resolve().parents[1]
PARITY_DIR = Path(os.environ.get("ONEPOSE_PARITY_DIR", REPO.parent / "shared" / "parity"))

# One persistent XLA compilation cache for the run, its workers and the subprocesses they start (set in the
# environment, which subprocesses inherit): the suite compiles the same train step, initialisers and
# networks in many tests (a resumed run recompiles its step, each CLI run its initialisers). The cache key is
# the optimised program with the compiler's version and flags, so a hit returns the program a compile would
# have built; results do not change, only the time. ONEPOSE_TEST_JAX_CACHE=off compiles everything afresh.
_cache = os.environ.setdefault("ONEPOSE_TEST_JAX_CACHE", str(REPO / ".pytest_cache" / "jax-compilation"))
if _cache != "off":
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _cache)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")
    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs",
                      float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))


@pytest.fixture
def unchecked():
    """Runtime shape checks off for one test (pyproject's `--jaxtyping-packages` turns them on for the suite).

    For tests of our own ValueError messages, which are what a caller without the checker gets: with it on,
    jaxtyping's TypeCheckError comes first. tests/ops/test_typecheck.py proves the checker is on otherwise.
    """
    import jaxtyping

    previous = jaxtyping.config.jaxtyping_disable
    jaxtyping.config.update("jaxtyping_disable", True)
    try:
        yield
    finally:
        jaxtyping.config.update("jaxtyping_disable", previous)


@pytest.fixture(scope="session")
def parity_dir() -> Path:
    """Folder of the torch reference's golden outputs; tests that need it skip only where it is absent."""
    if not (PARITY_DIR / "README.md").exists():
        pytest.skip(f"parity fixtures not found at {PARITY_DIR} (set ONEPOSE_PARITY_DIR)")
    return PARITY_DIR


@pytest.fixture(scope="session")
def cereal_capture(tmp_path_factory) -> Path:
    """One rendered object folder (two sequences of 16 frames, clean images) written by data/synth; read-only.

    Shared by the LoFTR pair and matching-quality tests, so the object is rendered once per session.
    """
    from ._captures import render_cereal

    return render_cereal(tmp_path_factory.mktemp("cap") / "0002-cereal", 3, frames=16, test_frames=None,
                         full_size=(200, 150), crop_size=96, degrade=0.0)


def pytest_collection_modifyitems(config, items):
    """Modules holding `slow` tests first, each module kept together (its module-scoped fixtures are built
    once per worker): xdist hands the long tests out at the start instead of leaving one worker on them while
    the other idles at the end."""
    slow_modules = {item.module.__name__ for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.module.__name__ not in slow_modules)
