"""Rendered test captures: the bundled 'cereal' object through `data.synth.render_capture` at a small preset."""

import dataclasses
from pathlib import Path


def render_cereal(out: Path, seed: int, **config) -> Path:
    """Render the bundled cereal into `out` with the 'tiny' capture preset, `config` replacing its fields
    (frames, test_frames, crop_size, full_size, ...); returns `out`."""
    from onepose_jax.data.synth import PRESETS, load_bundled, render_capture

    spec = next(o.spec for o in load_bundled().objects if o.spec.name == "cereal")
    render_capture(spec, out, seed=seed, config=dataclasses.replace(PRESETS["tiny"], **config))
    return out
