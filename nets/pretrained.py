"""Weights shipped inside the package (DESIGN "Presets and weights"): our own TINY networks, trained on rendered data.

Each entry of `SHIPPED` is a model folder `nets/weights/<name>/` written by `nets.checkpoint.save_model` (via
`onepose train export`) and the sha256 of that folder (`nets.checkpoint.checkpoint_sha256`), recorded when it
was exported; `nets/weights/README.md` gives, per entry, the exact training command, the step count, the
training log summary and the validation figures. Loading verifies the checksum, so a truncated or altered
folder is an error rather than a silently different network. Nothing is ever downloaded.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"

#: name -> sha256 of the shipped model folder
SHIPPED: dict[str, str] = {
    "loftr_sfm_tiny": "8dd353c6aea919edbbeb4996974d3a247b4118fd9d0e0e1207380e1b23a36ab8",  # 3100 + 3600 updates, see README
    "matcher_tiny": "023f43895652ba74b3e6577e533f279787542438c204d39df2ca9a16341e4a88",  # 600 + 1300 + 2000 + 1500 + 2500 updates, see README
}


def weights_path(name: str) -> Path:
    """Folder of the shipped weights `name` (it may be missing from a checkout or an install)."""
    if not name or "/" in name or "\\" in name or name.startswith("."):
        raise ValueError(f"shipped weight names are plain folder names, got {name!r}")
    return WEIGHTS_DIR / name


def load_shipped(name: str, *, verify: bool = True) -> tuple[Any, Any]:
    """(model, config) of the shipped weights `name`, checksum-verified unless `verify=False`.

    Raises FileNotFoundError naming the folder when the weights are absent, KeyError for a name that was
    never shipped, and `nets.checkpoint.CheckpointError` when the folder's sha256 differs from the record.
    """
    from onepose_jax.nets.checkpoint import load_model

    path = weights_path(name)
    if name not in SHIPPED:
        known = ", ".join(sorted(SHIPPED)) or "none yet"
        raise KeyError(f"no shipped weights named {name!r} (shipped: {known}); see {WEIGHTS_DIR / 'README.md'}")
    if not (path / "onepose_model.json").is_file():
        raise FileNotFoundError(
            f"{path}: the shipped weights {name!r} are missing from this installation (the package data "
            f"nets/weights/{name}/ was not installed or was deleted); reinstall the package, or train and export "
            f"them as {WEIGHTS_DIR / 'README.md'} describes"
        )
    return load_model(path, expected_sha256=SHIPPED[name] if verify else None)


def load_loftr(name: str = "loftr_sfm_tiny", *, verify: bool = True) -> tuple[Any, Any]:
    """Our shipped 2D-2D LoFTR: (`nets.loftr.LoFTR` in eval mode, its `LoFTRConfig`).

    The default for everything that needs a LoFTR when no converted official checkpoint is given (SfM
    matching and refinement, the matcher's point features, match-quality evaluation).
    """
    from onepose_jax.nets.loftr import LoFTR

    model, config = load_shipped(name, verify=verify)
    if not isinstance(model, LoFTR):
        raise TypeError(f"shipped weights {name!r} hold a {type(model).__name__}, not a LoFTR")
    model.eval()
    return model, config


def load_matcher(name: str = "matcher_tiny", *, verify: bool = True) -> tuple[Any, Any]:
    """Our shipped 2D-3D OnePose++ matcher: (`nets.matcher.OnePosePlusMatcher` in eval mode, its `MatcherConfig`).

    The default wherever the 2D-3D matcher runs when no converted official checkpoint is given. Its object
    models need point features from the shipped `loftr_sfm_tiny` (the backbone it was trained with).
    """
    from onepose_jax.nets.matcher import OnePosePlusMatcher

    model, config = load_shipped(name, verify=verify)
    if not isinstance(model, OnePosePlusMatcher):
        raise TypeError(f"shipped weights {name!r} hold a {type(model).__name__}, not a OnePose++ matcher")
    model.eval()
    return model, config
