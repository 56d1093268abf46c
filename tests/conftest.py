"""Test-wide settings: float32 at highest matmul precision, and where the parity fixtures live."""

import os
from pathlib import Path

import jax
import pytest

# Parity tolerances are float32 at full precision on both sides (DESIGN.md, "Parity").
jax.config.update("jax_default_matmul_precision", "highest")

REPO = Path(__file__).resolve().parents[1]
PARITY_DIR = Path(os.environ.get("ONEPOSE_PARITY_DIR", REPO.parent / "shared" / "parity"))


@pytest.fixture(scope="session")
def parity_dir() -> Path:
    """Folder of the torch reference's golden outputs; tests that need it skip only where it is absent."""
    if not (PARITY_DIR / "README.md").exists():
        pytest.skip(f"parity fixtures not found at {PARITY_DIR} (set ONEPOSE_PARITY_DIR)")
    return PARITY_DIR
