"""Fixtures of the pose-estimation tests (test_estimate, test_detect)."""

import dataclasses

import pytest


@pytest.fixture(scope="session")
def capture(tmp_path_factory):
    """A small rendered object (cereal): 6 reference and 3 test frames, 128 px crops, 160 x 128 full frames;
    read-only, rendered once per session (worker)."""
    from onepose_jax.data.synth import PRESETS, load_bundled, render_capture

    spec = next(o.spec for o in load_bundled().objects if o.spec.name == "cereal")
    cfg = dataclasses.replace(PRESETS["tiny"], frames=6, test_frames=3, crop_size=128, full_size=(160, 128))
    out = tmp_path_factory.mktemp("est") / "0002-cereal-textured"
    render_capture(spec, out, seed=2, config=cfg)
    return out
