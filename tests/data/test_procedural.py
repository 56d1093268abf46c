"""The procedural training set: the bundled file is the generator's output, and it holds no held-out input."""

import json

import pytest
from onepose_jax.data import procedural
from onepose_jax.data.objects import HELDOUT_PHOTO_LICENSES, PHOTO_LICENSES
from onepose_jax.data.synth import BUNDLED, load_bundled


def test_bundled_file_is_what_the_generator_writes():
    """Catches a hand edit or a generator change that was not written back (the docs give the command)."""
    on_disk = json.loads((BUNDLED / "procedural.json").read_text())
    count = len(on_disk["objects"])
    assert on_disk == json.loads(json.dumps(procedural.procedural_set(count, 0)))


def test_objects_use_training_inputs_only_and_every_material_kind():
    """No validation mesh, no held-out photograph; ids clear of the default set; all of it loads as specs."""
    default = load_bundled("default")
    proc = load_bundled("procedural")
    assert {o.split for o in proc.objects} == {"train"}
    val_meshes = {o.spec.shape[5:] for o in default.split("val") if o.spec.shape.startswith("mesh:")}
    assert val_meshes <= set(procedural.VALIDATION_MESHES)
    photos = set()
    for o in proc.objects:
        assert not (o.spec.shape.startswith("mesh:") and o.spec.shape[5:] in procedural.VALIDATION_MESHES)
        if ":" in o.spec.texture:
            photos.add(o.spec.texture.split(":", 1)[1])
    assert photos and photos <= set(PHOTO_LICENSES) and not photos & set(HELDOUT_PHOTO_LICENSES)
    assert not {o.id for o in proc.objects} & {o.id for o in default.objects}
    assert not {o.spec.name for o in proc.objects} & {o.spec.name for o in default.objects}
    kinds = {o.spec.texture.split(":")[0] for o in proc.objects}
    assert {"photo", "lowtex", "plain"} <= kinds


def test_generator_is_seeded_and_checks_its_count():
    assert procedural.procedural_objects(5, 3) == procedural.procedural_objects(5, 3)
    assert procedural.procedural_objects(5, 3) != procedural.procedural_objects(5, 4)
    with pytest.raises(ValueError, match="count"):
        procedural.procedural_objects(0)
