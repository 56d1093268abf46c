"""Weights shipped inside the package (docs/architecture.md): our own TINY networks, trained on rendered data.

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
    "loftr_sfm_tiny": "1096572000ac03790fed844c40173e98c616fb5f66b3412533fcacf78a07ec4f",  # 3100 + 3600 updates at 192 px, see README
    "matcher_tiny": "7568b45b22c1a084f40b8b1d04d1bb95644b58a75754bc0e12e7c65f1965dd10",  # 600 + 1300 + 2000 + 1500 + 2500 updates at 256 px, see README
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


#: the network classes of `load_network`'s kinds, by module path (imported when loading)
KINDS = {"loftr": ("onepose_jax.nets.loftr", "LoFTR", "loftr_sfm_tiny"),
         "matcher": ("onepose_jax.nets.matcher", "OnePosePlusMatcher", "matcher_tiny")}


def load_network(kind: str, weights: str | Path | None = None, *, name: str | None = None,
                 verify: bool = True) -> tuple[Any, Any]:
    """The one loader of our networks: (model in eval mode, its config) of `kind` ("loftr": the 2D-2D LoFTR of
    the SfM, detection and evaluation; "matcher": the OnePose++ 2D-3D matcher) from a checkpoint folder
    `weights` (`onepose convert`, `onepose train export`), or the shipped weights `name` (default: the kind's
    shipped TINY network, checksum-verified unless `verify=False`) where `weights` is None. ValueError where
    the folder holds another network."""
    import importlib

    from onepose_jax.nets.checkpoint import load_model

    if kind not in KINDS:
        raise ValueError(f"unknown network kind {kind!r}; use one of {sorted(KINDS)}")
    module, cls_name, default = KINDS[kind]
    if weights is None:
        model, config = load_shipped(name or default, verify=verify)
        where = f"shipped weights {name or default!r}"
    else:
        model, config = load_model(weights)
        where = str(weights)
    cls = getattr(importlib.import_module(module), cls_name)
    if not isinstance(model, cls):
        raise ValueError(f"{where}: holds a {type(model).__name__}, not a {cls_name}")
    model.eval()
    return model, config


def trained_side(weights: str | Path | None = None, kind: str = "matcher") -> int | None:
    """The side of the square crops a checkpoint was trained at (its metadata's "side", written by `onepose
    train export`), or of the kind's shipped weights where `weights` is None; None where it is not recorded
    (a converted official checkpoint). `onepose reconstruct` builds object models at the matcher's side."""
    from onepose_jax.nets.checkpoint import read_manifest

    path = weights_path(KINDS[kind][2]) if weights is None else Path(weights)
    side = read_manifest(path).get("metadata", {}).get("side")
    return None if side is None else int(side)


def build_side(side: int | None, matcher_weights: str | Path | None = None) -> int | None:
    """The side an object model is built at: `side` where given, else the side its matcher (`matcher_weights`,
    None: the shipped one) was trained at (`trained_side`); None (the crops' own side) where neither is known.
    The one default of `onepose reconstruct`, `evaluate-poses` and `demo`."""
    return side if side is not None else trained_side(matcher_weights)


def load_loftr(name: str = "loftr_sfm_tiny", *, verify: bool = True) -> tuple[Any, Any]:
    """Our shipped 2D-2D LoFTR: (`nets.loftr.LoFTR` in eval mode, its `LoFTRConfig`), `load_network("loftr")`.

    The default for everything that needs a LoFTR when no converted official checkpoint is given (SfM
    matching and refinement, the matcher's point features, match-quality evaluation).
    """
    return load_network("loftr", name=name, verify=verify)


def load_matcher(name: str = "matcher_tiny", *, verify: bool = True) -> tuple[Any, Any]:
    """Our shipped 2D-3D OnePose++ matcher: (`nets.matcher.OnePosePlusMatcher` in eval mode, its
    `MatcherConfig`), `load_network("matcher")`.

    The default wherever the 2D-3D matcher runs when no converted official checkpoint is given. Its object
    models need point features from the shipped `loftr_sfm_tiny` (the backbone it was trained with).
    """
    return load_network("matcher", name=name, verify=verify)
