"""Fixtures of the pose-estimation tests (test_estimate, test_detect)."""


import pytest


@pytest.fixture(scope="session")
def capture(tmp_path_factory):
    """A small rendered object (cereal): 6 reference and 3 test frames, 128 px crops, 160 x 128 full frames;
    read-only, rendered once per session (worker)."""
    from .._captures import render_cereal

    return render_cereal(tmp_path_factory.mktemp("est") / "0002-cereal-textured", 2, frames=6, test_frames=3,
                         crop_size=128, full_size=(160, 128))
