"""`onepose import-model`: the torch reference's SfM output of one object -> our object model folder.

    onepose import-model REFERENCE_OUTPUT_DIR --out MODEL_DIR [--data-root DIR] [--overwrite]

REFERENCE_OUTPUT_DIR is the reference's `sfm_output/outputs_softmax_loftr_loftr/<object>/` folder (or its
`anno/`); see `sfm/reference_import.py` for what is read.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from onepose_jax.cli._args import parse
from tyro.conf import Positional

COMMAND = "import-model"
HELP = "the torch reference's SfM output (anno/anno_3d_average*.npz, anno_2d.json) -> an object model folder"


@dataclass(frozen=True)
class ImportModelArgs:
    """Import the reference's SfM output of one object as an object model (points, coarse and fine features,
    tracks from its 2D annotations where they are found)."""

    reference: Positional[Path]
    """the reference's SfM output folder of one object (holding anno/), or that anno/ folder"""
    out: Path
    """object model folder to write"""
    data_root: Path | None = None
    """where to look for the 2D annotation files when their recorded paths do not exist (default: two levels up)"""
    overwrite: bool = False
    """replace --out if it exists"""


def run(argv: list[str]) -> int:
    args = parse(ImportModelArgs, argv, prog="onepose import-model")
    from onepose_jax.sfm.reference_import import import_reference_model

    model = import_reference_model(args.reference, args.data_root)
    model.save(args.out, overwrite=args.overwrite)
    prov = model.provenance
    print(f"imported {model.num_points} points ({model.desc_coarse.shape[1]}-d coarse, {model.desc_fine.shape[1]}-d "
          f"fine features), {len(model.obs_frame)} observations in {prov['images_with_2d_annotations']} images "
          f"({prov['2d_annotations_not_found']} 2D annotation files not found) -> {args.out}")
    return 0
