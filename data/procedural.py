"""A larger, seeded set of training objects for the 2D-3D matcher: random shapes, sizes, proportions and
materials drawn from the training pool only (training photographs, meshes that no validation object uses).

The bundled set `data/bundled/procedural.json` is this generator's output, written by

    python -m onepose_jax.data.procedural --count 40 --seed 0 > data/bundled/procedural.json

and rendered like any other set (`onepose render --set procedural --out DIR`); scenes and lighting are
drawn per object by `synth.plan_sequences`, so each object also gets its own backgrounds. The file is kept
in the repository (users read and edit it like `default.json`); `tests/data/test_procedural.py` checks that
it is what the generator writes and that no held-out photograph or validation mesh is in it.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from .objects import MESH_ASSETS, PHOTO_LICENSES, SHAPES

# Meshes of the bundled validation objects: never used for training objects.
VALIDATION_MESHES = ("domino", "blob000")
FIRST_ID = 101  # clear of the default set's ids, so both sets can be rendered into one folder

# (kind, weight): photo textures are the common case, a third low-texture, a few plain colours.
_MATERIALS = (("photo", 0.6), ("lowtex", 0.3), ("plain", 0.1))


def training_meshes() -> list[str]:
    """The vendored meshes a training object may use (all but the validation objects')."""
    return [name for name in MESH_ASSETS if name not in VALIDATION_MESHES]


def procedural_objects(count: int, seed: int = 0) -> list[dict]:
    """`count` object entries (the `data/bundled/*.json` format, split 'train'), a pure function of the seed."""
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    rng = np.random.default_rng(seed)
    photos = sorted(PHOTO_LICENSES)
    shapes = list(SHAPES) + [f"mesh:{m}" for m in training_meshes()]
    kinds, weights = zip(*_MATERIALS, strict=True)
    entries = []
    for k in range(count):
        shape = shapes[rng.integers(len(shapes))]
        kind = kinds[rng.choice(len(kinds), p=np.asarray(weights) / sum(weights))]
        mesh = shape[5:] if shape.startswith("mesh:") else None
        if kind == "photo" and mesh is not None and MESH_ASSETS[mesh][1] is not None and rng.random() < 0.5:
            texture = "asset"
        elif kind == "plain":
            texture = "plain"
        else:
            texture = f"{kind}:{photos[rng.integers(len(photos))]}"
        entry = {"id": FIRST_ID + k, "split": "train", "name": f"p{k:03d}{mesh or shape}",
                 "shape": shape, "size_m": round(float(rng.uniform(0.08, 0.25)), 3), "texture": texture}
        # proportions: free for procedural shapes and the jenga block (a cube in its file), mild for meshes
        low = 0.35 if mesh is None or mesh == "jenga" else 0.7
        entry["aspect"] = [round(float(v), 2) for v in rng.uniform(low, 1.0, size=3)]
        if texture != "asset":
            entry["color"] = [round(float(v), 2) for v in rng.uniform(0.35, 0.95, size=3)]
        entries.append(entry)
    return entries


def procedural_set(count: int, seed: int = 0) -> dict:
    """The whole set file (`data/bundled/<name>.json` layout) for `count` objects drawn with `seed`."""
    return {
        "name": "procedural",
        "about": (f"{count} training objects drawn at random (shape, size, proportions, material) from the "
                  f"training pool by onepose_jax.data.procedural (--count {count} --seed {seed}); no validation "
                  "photograph or mesh. Render with `onepose render --set procedural --out DIR`."),
        "seed": 0,  # the render seed (scenes, paths, noise), not the generator's
        "preset": "default",
        "objects": procedural_objects(count, seed),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--count", type=int, default=40, help="number of objects (default 40)")
    parser.add_argument("--seed", type=int, default=0, help="generator seed (default 0)")
    args = parser.parse_args(argv)
    json.dump(procedural_set(args.count, args.seed), sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
