"""Rendered captures: the OnePose reader accepts them, their ground truth is exact, same seed same files."""

import json
from dataclasses import asdict, replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from onepose_jax.cli.main import main as onepose_main
from onepose_jax.data import onepose as op
from onepose_jax.data.objects import ObjectSpec, build_object
from onepose_jax.data.raycast import raycast_depth
from onepose_jax.data.render import Renderer
from onepose_jax.data.scenes import BACKDROP_PHOTOS, HELDOUT_BACKDROPS
from onepose_jax.data.synth import DEPTH_SCALE, PRESETS, load_bundled, render_capture

TINY = replace(PRESETS["tiny"], frames=3, test_frames=None, occluder_test=False)


def render_cli(argv: list[str]) -> int:
    """`onepose render ARGV`: its exit status (errors are printed on stderr by cli.main)."""
    return onepose_main(["render", *argv])
SPEC = ObjectSpec("duck", "mesh:duck", 0.15, "asset")
# Depth PNGs hold 0.1 mm steps: rounding is at most 0.05 mm, and the rendered depth agrees with the ray
# cast to 5 um (tests/data/test_render_geometry.py), so 0.06 mm bounds the stored error.
PNG_DEPTH_TOL_M = 0.5 / DEPTH_SCALE + 1e-5


@pytest.fixture(scope="module")
def renderer():
    r = Renderer()
    yield r
    r.release()


@pytest.fixture(scope="module")
def capture(tmp_path_factory, renderer):
    out = tmp_path_factory.mktemp("cap") / "0001-duck-textured"
    render_capture(SPEC, out, seed=5, config=TINY, renderer=renderer)
    return out


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_reader_accepts_capture_and_layout_is_complete(capture):
    obj = op.read_object(capture)
    assert [p.name for p in obj.sequence_dirs] == ["duck-1", "duck-2"]
    model = build_object(SPEC)
    np.testing.assert_array_equal(obj.box_corners, model.box3d_corners)
    for i in (0, -1):
        seq = obj.sequence(i, extras=("depth", "mask"), decode_images=True)
        assert len(seq) == TINY.frames
        assert seq.K_full is not None and seq.full_image_paths is not None and seq.reproj_box is not None
        crop = cv2.imread(str(seq.image_paths[0]), cv2.IMREAD_UNCHANGED)
        full = cv2.imread(str(seq.full_image_paths[0]), cv2.IMREAD_UNCHANGED)
        assert crop.shape == (TINY.crop_size, TINY.crop_size, 3) and full.shape == (120, 160, 3)
        depth = op.read_extra(seq.extra_paths["depth"][0])
        mask = op.read_extra(seq.extra_paths["mask"][0])
        assert depth.dtype == np.uint16 and depth.shape == (120, 160)
        assert mask.dtype == np.uint8 and set(np.unique(mask)) <= {0, 255} and (mask == 255).any()
        # the stored box projection is the box seen through the stored K and pose
        for k in range(len(seq)):
            X = obj.box_corners @ seq.T_cam_obj[k, :3, :3].T + seq.T_cam_obj[k, :3, 3]
            uv = X @ seq.K_full[k].T
            np.testing.assert_allclose(seq.reproj_box[k], uv[:, :2] / uv[:, 2:], atol=1e-9)
    meta = json.loads((capture / "render.json").read_text())
    ref, test = meta["sequences"]
    assert ref["background"] != test["background"] and ref["lighting"] != test["lighting"]
    assert float((capture / "diameter.txt").read_text()) == pytest.approx(np.linalg.norm(model.extent), rel=0.3)


def test_written_poses_are_rigid_and_paths_turn_around_the_object(capture):
    for name in ("duck-1", "duck-2"):
        seq = op.read_sequence(capture / name)
        R = seq.T_cam_obj[:, :3, :3]
        np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
        np.testing.assert_array_equal(seq.T_cam_obj[:, 3], np.broadcast_to([0, 0, 0, 1.0], (len(seq), 4)))
        centres = -np.einsum("nji,nj->ni", R, seq.T_cam_obj[:, :3, 3])  # camera centres in the object frame
        az = np.unwrap(np.arctan2(centres[:, 1], centres[:, 0]))
        assert abs(az[-1] - az[0]) > 2 * np.pi * (len(seq) - 1) / len(seq) * 0.8  # most of a full turn
        assert np.all(centres[:, 2] > 0)  # above the support plane


def test_mask_and_depth_files_agree_with_mesh(capture):
    model = build_object(SPEC)
    mesh, _, T_part = model.parts[0]
    verts = mesh.vertices @ T_part[:3, :3].T + T_part[:3, 3]
    normals = mesh.normals @ T_part[:3, :3].T
    tris = verts[mesh.faces]
    seq = op.read_sequence(capture / "duck-1", extras=("depth", "mask"))
    checked = 0
    for k in range(len(seq)):
        K, T = seq.K_full[k], seq.T_cam_obj[k]
        mask = op.read_extra(seq.extra_paths["mask"][k]) > 0
        depth = op.read_extra(seq.extra_paths["depth"][k]).astype(np.float64) / DEPTH_SCALE
        Xc = verts @ T[:3, :3].T + T[:3, 3]
        facing = np.einsum("nk,nk->n", normals @ T[:3, :3].T, -Xc / np.linalg.norm(Xc, axis=1)[:, None]) > 0.2
        uv = Xc @ K.T
        uv = uv[:, :2] / uv[:, 2:]
        keep = np.nonzero(facing & (uv.min(1) > 1) & (uv[:, 0] < 158) & (uv[:, 1] < 118))[0]
        unhidden = raycast_depth(K, T, tris, uv[keep]) >= Xc[keep, 2] * (1 - 1e-6) - 1e-7
        px = np.rint(uv[keep[unhidden]]).astype(int)
        grown = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        assert grown[px[:, 1], px[:, 0]].all()  # visible vertices inside the mask, 1 px boundary
        inner = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        px = px[inner[px[:, 1], px[:, 0]]]
        ref = raycast_depth(K, T, tris, px.astype(float))
        np.testing.assert_allclose(depth[px[:, 1], px[:, 0]], ref, rtol=0, atol=PNG_DEPTH_TOL_M)
        checked += len(px)
    assert checked > 20


def test_same_seed_same_files_other_seed_other_files(tmp_path, renderer, capture):
    again = tmp_path / "again"
    render_capture(SPEC, again, seed=5, config=TINY, renderer=renderer)
    a, b = _files(capture), _files(again)
    assert a.keys() == b.keys()
    assert [k for k in a if a[k] != b[k]] == []
    other = tmp_path / "other"
    render_capture(SPEC, other, seed=6, config=TINY, renderer=renderer)
    c = _files(other)
    assert a["duck-1/poses_ba/0.txt"] != c["duck-1/poses_ba/0.txt"]
    assert a["duck-1/color/0.png"] != c["duck-1/color/0.png"]


def test_bundled_set_definition():
    bundle = load_bundled("default")
    assert len(bundle.objects) >= 12
    train, val = bundle.split("train"), bundle.split("val")
    assert train and val and not {o.spec.name for o in train} & {o.spec.name for o in val}
    for part in (train, val):
        assert any(o.spec.textured for o in part) and any(not o.spec.textured for o in part)
    assert all(0.05 <= o.spec.size_m <= 0.30 for o in bundle.objects)
    assert len({o.dir_name for o in bundle.objects}) == len(bundle.objects)
    with pytest.raises(FileNotFoundError, match="no bundled set"):
        load_bundled("nope")


def test_tiny_preset_gives_training_pairs(tmp_path):
    """`render --preset tiny` is offered for quick looks and tests: its captures must train (pairs 10-40
    degrees apart in the reference sequence) and evaluate (a test sequence)."""
    from onepose_jax.data.view_pairs import PairConfig, ViewPairs

    spec = next(o.spec for o in load_bundled().objects if o.spec.name == "cereal")
    out = tmp_path / "0002-cereal"
    render_capture(spec, out, seed=0, config=PRESETS["tiny"])
    obj = op.read_object(out)
    assert [len(op.read_sequence(p)) for p in obj.sequence_dirs] == [12, 4]
    pairs = ViewPairs([obj.sequence_dirs[0]], PairConfig(size=64, max_deg=40.0))
    assert len(pairs.candidates) >= 12  # every view has a neighbour 30 degrees on


def test_cli_renders_and_reader_accepts(tmp_path, capsys):
    out = tmp_path / "set"
    rc = render_cli(["--out", str(out), "--objects", "cereal,stone", "--frames", "2", "--preset", "tiny",
                     "--jobs", "1"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "0002-cereal-textured" in text and "0013-stone-lowtexture" in text and "wrote 2 objects" in text
    summary = json.loads((out / "render_summary.json").read_text())
    assert summary["split"] == {"train": ["0002-cereal-textured"], "val": ["0013-stone-lowtexture"]}
    for name in summary["split"]["train"] + summary["split"]["val"]:
        obj = op.read_object(out / name)
        assert all(len(op.read_sequence(p, extras=("depth", "mask"))) == 2 for p in obj.sequence_dirs)
    # validation objects are rendered in front of the held-out photographs, training objects are not
    backdrops = {n: json.loads((out / n / "render.json").read_text())["config"]["backdrops"]
                 for n in ("0002-cereal-textured", "0013-stone-lowtexture")}
    assert backdrops == {"0002-cereal-textured": list(BACKDROP_PHOTOS),
                         "0013-stone-lowtexture": list(HELDOUT_BACKDROPS)}
    assert render_cli(["--out", str(out), "--objects", "teapot"]) == 2
    assert "no object 'teapot'" in capsys.readouterr().err
    assert render_cli(["--out", str(out), "--jobs", "0"]) == 2
    assert "--jobs must be >= 1" in capsys.readouterr().err
    assert render_cli(["--out", str(out), "--test-frames", "0"]) == 2
    assert "test_frames must be >= 1" in capsys.readouterr().err


def test_cli_relight_writes_re_renders_of_the_reference_sequence(tmp_path, capsys):
    out = tmp_path / "relit"
    assert render_cli(["--out", str(out), "--objects", "cereal", "--frames", "2", "--preset", "tiny", "--jobs", "1",
                       "--relight", "2"]) == 0
    assert "cereal-1-relit1 2f" in capsys.readouterr().out
    obj = op.read_object(out / "0002-cereal-textured")
    assert [p.name for p in obj.sequence_dirs] == ["cereal-1-relit1", "cereal-1-relit2"]
    assert json.loads((out / "render_summary.json").read_text())["relight"] == 2
    assert render_cli(["--out", str(out), "--relight", "-1"]) == 2
    assert "--relight must be >= 0" in capsys.readouterr().err
    assert render_cli(["--out", str(out), "--move", "10"]) == 2
    assert "give --relight K too" in capsys.readouterr().err
    assert render_cli(["--out", str(out), "--relight", "1", "--move", "120"]) == 2
    assert "--move must be in [0, 90]" in capsys.readouterr().err


def test_backgrounds_and_occluders_draw_their_photographs_from_the_given_pool():
    from onepose_jax.data.objects import load_photo
    from onepose_jax.data.scenes import background, occluder

    pool = ("cell", "text")
    allowed = {id(load_photo(p)) for p in pool}
    for kind in ("plane", "room", "clutter"):
        items = background(kind, np.random.default_rng(1), floor_z=0.0, keep_out=1.0, photos=pool)
        items.append(occluder(np.random.default_rng(2), extent=np.full(3, 0.1), floor_z=0.0, photos=pool))
        assert {id(d.material.texture) for d in items} <= allowed
    with pytest.raises(ValueError, match="backdrop photos"):
        background("plane", np.random.default_rng(0), floor_z=0.0, keep_out=1.0, photos=("teapot",))
    with pytest.raises(ValueError, match="backdrop photos"):
        replace(PRESETS["tiny"], backdrops=())


def test_cli_frame_counts_with_a_preset_that_shortens_the_test_sequence(tmp_path):
    small = PRESETS["small"]
    assert small.test_frames is not None and small.test_frames < small.frames
    out = tmp_path / "set"
    # --frames alone sets both sequences, --test-frames the test one
    for argv, counts in ((["--frames", "2"], [2, 2]), (["--frames", "2", "--test-frames", "1"], [2, 1])):
        assert render_cli(["--out", str(out), "--objects", "ball", "--preset", "small", "--jobs", "1",
                           "--no-degrade", *argv]) == 0
        summary = json.loads((out / "render_summary.json").read_text())
        assert [s["frames"] for s in summary["objects"][0]["sequences"]] == counts


def test_reference_crop_is_black_outside_the_box_band(tmp_path, renderer):
    from onepose_jax.data.crop import crop_from_corners

    # a flat wide box: its 2D box is wider than tall, so the reference crop has black bands
    spec = ObjectSpec("book", "box", 0.2, "photo:camera", aspect=(1.0, 0.75, 0.2))
    render_capture(spec, tmp_path / "book", seed=1, config=TINY, renderer=renderer)
    seq = op.read_sequence(tmp_path / "book" / "book-1")
    banded = 0
    for k in range(len(seq)):
        bc = crop_from_corners(seq.reproj_box[k], TINY.crop_size)
        crop = cv2.imread(str(seq.image_paths[k]), cv2.IMREAD_UNCHANGED)
        x0, y0, x1, y1 = bc.box
        top, bottom = bc.corners_to_crop(np.array([[x0, y0], [x1, y1]], float))[:, 1]
        rows = np.arange(TINY.crop_size)
        outside = (rows < np.floor(top) - 1) | (rows > np.ceil(bottom) + 1)
        assert (crop[outside] == 0).all()
        assert crop[~outside].any()
        banded += int(outside.sum() >= 4)
    assert banded >= 1


def test_look_at_centres_the_target():
    from onepose_jax.data.scenes import look_at
    from onepose_jax.data.synth import full_intrinsics
    from onepose_jax.ops.geometry import project_points

    K = full_intrinsics(TINY)
    rng = np.random.default_rng(1)
    for _ in range(5):
        target = rng.normal(0, 0.05, 3)
        T = look_at(rng.normal(0, 0.5, 3) + [0, 0, 0.6], target, roll=rng.uniform(-1, 1))
        np.testing.assert_allclose(project_points(K, T, target[None])[0], K[:2, 2], atol=1e-9)
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)


def test_degradation_lookup_matches_per_pixel_tone_curve_and_noise_has_its_sigma():
    from onepose_jax.data.scenes import Degradation, apply_degradation, draw_degradation

    img = np.random.default_rng(0).integers(0, 256, (37, 53, 3), dtype=np.uint8)
    for gain, gamma, sigma in ((1.3, 0.9, 0.0), (0.7, 1.2, 2.5), (1.0, 1.0, 0.0)):
        deg = Degradation(gain=gain, gamma=gamma, noise_sigma=sigma)
        got = apply_degradation(img, deg, np.random.default_rng(1))
        # the documented order evaluated at every pixel, in float32
        x = np.clip(img.astype(np.float32) / 255.0 * np.float32(gain), 0, 1) ** np.float32(gamma) * 255.0
        x = x + np.random.default_rng(1).standard_normal(x.shape, dtype=np.float32) * np.float32(sigma)
        np.testing.assert_array_equal(got, np.clip(np.rint(x), 0, 255).astype(np.uint8))
    np.testing.assert_array_equal(apply_degradation(img, draw_degradation(np.random.default_rng(2), 0.0), None), img)
    flat = np.full((200, 200, 3), 128, np.uint8)
    noisy = apply_degradation(flat, Degradation(noise_sigma=3.0), np.random.default_rng(3)).astype(float)
    assert abs(noisy.mean() - 128) < 0.1 and abs(noisy.std() - 3.0) < 0.1  # rounding adds 1/12 to the variance
    blurred = apply_degradation(img, Degradation(blur_sigma=1.0), np.random.default_rng(4))
    assert blurred.std() < 0.8 * img.std()  # the blur path smooths


def test_crop_depth_and_mask_follow_k_crop_and_test_frames_sets_the_test_length(tmp_path, renderer):
    from onepose_jax.data.crop import crop_from_corners

    spec = ObjectSpec("book", "box", 0.2, "photo:camera", aspect=(1.0, 0.75, 0.2))
    cfg = replace(TINY, test_frames=2, crop_depth=True)
    render_capture(spec, tmp_path / "book", seed=1, config=cfg, renderer=renderer)
    model = build_object(spec)
    tris = np.concatenate([(m.vertices @ T[:3, :3].T + T[:3, 3])[m.faces] for m, _, T in model.parts])
    S = cfg.crop_size
    ys, xs = np.mgrid[0:S, 0:S]
    checked = 0
    for name, n in (("book-1", 3), ("book-2", 2)):
        seq = op.read_sequence(tmp_path / "book" / name, extras=("depth", "mask", "depth_crop", "mask_crop"))
        assert len(seq) == n
        for k in range(n):
            depth = op.read_extra(seq.extra_paths["depth_crop"][k]).astype(np.float64) / DEPTH_SCALE
            mask = op.read_extra(seq.extra_paths["mask_crop"][k]) > 0
            assert depth.shape == (S, S) and mask.any()
            # every pixel centre: the ray cast through K_crop finds the object exactly where the mask says
            # (but for the 1 px silhouette boundary), at the stored depth
            px = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
            hit = raycast_depth(seq.K_crop[k], seq.T_cam_obj[k], tris, px).reshape(S, S)
            inner = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
            outer = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
            # compared where the crop shows the scene (not degraded: the reference crop's blanks are 0)
            filled = cv2.imread(str(seq.image_paths[k]), cv2.IMREAD_UNCHANGED).any(axis=2)
            assert (hit[inner] > 0).all() and not (hit[filled & ~outer] > 0).any()
            np.testing.assert_allclose(depth[inner], hit[inner], rtol=0, atol=PNG_DEPTH_TOL_M)
            # black bands of the reference crop: no depth and no mask there either
            bc = crop_from_corners(seq.reproj_box[k], S)
            x0, y0, x1, y1 = bc.box
            top, bottom = bc.corners_to_crop(np.array([[x0, y0], [x1, y1]], float))[:, 1]
            outside = (ys < np.floor(top) - 1) | (ys > np.ceil(bottom) + 1)
            assert not depth[outside].any() and not mask[outside].any()
            checked += int(inner.sum())
    assert checked > 100
    meta = json.loads((tmp_path / "book" / "render.json").read_text())
    assert meta["config"]["test_frames"] == 2 and meta["config"]["crop_depth"] is True


def test_parallel_jobs_write_the_same_files(tmp_path):
    from onepose_jax.data.synth import render_set

    objects = [o for o in load_bundled("default").objects if o.spec.name in ("can", "stone")]
    cfg = replace(TINY, frames=2)
    serial = [s for _, s in render_set(objects, tmp_path / "one", seed=4, config=cfg, jobs=1)]
    parallel = list(render_set(objects, tmp_path / "two", seed=4, config=cfg, jobs=2))
    assert [o.spec.name for o, _ in parallel] == ["can", "stone"]  # the order of the objects
    for s, (_, p) in zip(serial, parallel, strict=True):
        assert {k: v for k, v in s.items() if k != "seconds"} == {k: v for k, v in p.items() if k != "seconds"}
    a, b = _files(tmp_path / "one"), _files(tmp_path / "two")
    assert len(a) > 40 and a.keys() == b.keys()
    assert [k for k in a if a[k] != b[k]] == []
    with pytest.raises(ValueError, match="jobs must be >= 1"):
        next(render_set(objects, tmp_path / "x", seed=4, config=cfg, jobs=0))


def test_auto_jobs_one_per_cpu_for_real_work_one_for_tiny_sets():
    from onepose_jax.data.synth import auto_jobs, cpu_count

    assert auto_jobs(15, PRESETS["tiny"]) == 1  # starting a worker costs more than the whole set
    assert auto_jobs(15, PRESETS["default"]) == min(cpu_count(), 15)
    assert auto_jobs(1, PRESETS["default"]) == 1
    assert 1 <= auto_jobs(1000, PRESETS["default"]) == cpu_count()


def test_relit_sequences_share_the_reference_path_under_other_scenes(tmp_path, renderer, capture):
    """`relight_capture`: each re-render holds the reference sequence's frames with byte-identical poses and
    crop intrinsics (so the frame's SfM ground truth holds), other images and another background and lighting
    than the reference's; same seed, same files. Catches a path drawn after the scene (poses would differ)
    and a re-render that is the reference again."""
    from onepose_jax.data.synth import plan_relit, relight_capture

    out = tmp_path / "relit" / capture.name
    summary = relight_capture(SPEC, out, seed=5, variants=2, config=TINY, renderer=renderer)
    assert [s["sequence"] for s in summary["sequences"]] == ["duck-1-relit1", "duck-1-relit2"]
    obj = op.read_object(out)
    assert [p.name for p in obj.sequence_dirs] == ["duck-1-relit1", "duck-1-relit2"]
    ref, files = _files(capture / "duck-1"), [_files(p) for p in obj.sequence_dirs]
    meta = json.loads((out / "render.json").read_text())
    ref_plan = json.loads((capture / "render.json").read_text())["sequences"][0]
    assert meta["relit_of"] == ref_plan
    for f, plan in zip(files, meta["sequences"], strict=True):
        assert f.keys() == ref.keys()
        for k in ref:
            if k.startswith(("poses_ba/", "intrin_ba/", "intrin/", "reproj_box/", "intrinsics.txt")):
                assert f[k] == ref[k], k
            elif k.startswith(("color/", "color_full/", "depth/")):
                assert f[k] != ref[k], k
            else:  # the object's visible part: the reference's, less what an occluder hides
                mask, ref_mask = (cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_UNCHANGED) for b in (f[k], ref[k]))
                assert k.startswith("mask/") and not (mask & ~ref_mask).any() and mask.any(), k
        assert plan["background"] != ref_plan["background"] and plan["lighting"] != ref_plan["lighting"]
    assert files[0]["color/0.png"] != files[1]["color/0.png"]
    again = tmp_path / "again"
    relight_capture(SPEC, again, seed=5, variants=2, config=TINY, renderer=renderer)
    assert _files(again) == _files(out)
    # render.json records the plans; asking for more variants keeps the first ones
    assert [dict(asdict(p), scene_seed=s) for p, s in plan_relit(SPEC, 5, 3)[:2]] == meta["sequences"]
    with pytest.raises(ValueError, match="variants must be >= 1"):
        plan_relit(SPEC, 5, 0)


def test_move_cameras_turns_each_camera_about_the_object_axis():
    """`move_cameras`: every camera keeps its distance, height and image of the object centre, and its centre
    turns about z by 1/2 to 1 times the angle, both ways over a sequence. Catches a turn about another axis
    or point, and a rotation applied on the camera side (the object would leave the view centre)."""
    from onepose_jax.data.synth import move_cameras

    rng = np.random.default_rng(0)
    poses = np.tile(np.eye(4), (40, 1, 1))
    for T in poses:  # cameras looking at the origin from random directions above the floor
        c = rng.normal(size=3)
        c[2] = abs(c[2])
        c *= 0.5 / np.linalg.norm(c)
        z = -c / np.linalg.norm(c)
        x = np.cross(z, [0, 0, 1.0])
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        T[:3, :3], T[:3, 3] = R, -R @ c
    moved = move_cameras(poses, np.random.default_rng(1), 20.0)
    centre = lambda T: -np.swapaxes(T[:, :3, :3], 1, 2) @ T[:, :3, 3:]  # noqa: E731
    c0, c1 = centre(poses)[..., 0], centre(moved)[..., 0]
    np.testing.assert_allclose(np.linalg.norm(c1, axis=1), np.linalg.norm(c0, axis=1), atol=1e-12)
    np.testing.assert_allclose(c1[:, 2], c0[:, 2], atol=1e-12)
    np.testing.assert_allclose(moved[:, :3, 3], poses[:, :3, 3], atol=1e-12)  # the origin stays where it was seen
    turn = np.degrees(np.arctan2(c0[:, 0] * c1[:, 1] - c0[:, 1] * c1[:, 0], (c0[:, :2] * c1[:, :2]).sum(1)))
    assert (np.abs(turn) >= 10 - 1e-9).all() and (np.abs(turn) <= 20 + 1e-9).all()
    assert (turn > 0).any() and (turn < 0).any()
    with pytest.raises(ValueError, match="move_deg must be in"):
        move_cameras(poses, rng, 0.0)


def test_moved_re_renders_show_the_object_under_their_own_poses(tmp_path, renderer, capture):
    """`relight_capture(..., move_deg=20)`: sequences `<ref>-moved<k>` with the reference's frame names and
    each camera turned about the object's z axis by 10-20 degrees; the rendered depth is the object's under the
    written pose (ray cast through the mesh), not under the reference's. Catches a pose written that is not the
    one rendered, and moved re-renders that reuse the relit ones' names or scenes."""
    from onepose_jax.data.synth import plan_relit, relight_capture

    out = tmp_path / "moved" / capture.name
    summary = relight_capture(SPEC, out, seed=5, variants=2, config=TINY, renderer=renderer, move_deg=20.0)
    assert [s["sequence"] for s in summary["sequences"]] == ["duck-1-moved1", "duck-1-moved2"]
    meta = json.loads((out / "render.json").read_text())
    assert [s["move_deg"] for s in meta["sequences"]] == [20.0, 20.0]
    assert {s["scene_seed"][-1] for s in meta["sequences"]}.isdisjoint(
        s for _, seed in plan_relit(SPEC, 5, 2) for s in seed[-1:])
    model = build_object(SPEC)
    tris = np.concatenate([(m.vertices @ T[:3, :3].T + T[:3, 3])[m.faces] for m, _, T in model.parts])
    ref = op.read_sequence(capture / "duck-1")
    checked = 0
    for name in ("duck-1-moved1", "duck-1-moved2"):
        seq = op.read_sequence(out / name, extras=("depth", "mask"))
        assert [p.name for p in seq.image_paths] == [p.name for p in ref.image_paths]
        rel = np.swapaxes(ref.T_cam_obj[:, :3, :3], 1, 2) @ seq.T_cam_obj[:, :3, :3]
        np.testing.assert_allclose(rel[:, 2, 2], 1.0, atol=1e-12)  # a turn about z only
        angle = np.degrees(np.abs(np.arctan2(rel[:, 1, 0], rel[:, 0, 0])))
        assert (angle >= 10 - 1e-9).all() and (angle <= 20 + 1e-9).all()
        for k in range(len(seq)):
            depth = op.read_extra(seq.extra_paths["depth"][k]).astype(np.float64) / DEPTH_SCALE
            mask = op.read_extra(seq.extra_paths["mask"][k]) > 0
            inner = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
            # away from the silhouette and from the duck's own depth edges (head before body), where a pixel's
            # depth sample may come from either side
            d32, ones = depth.astype(np.float32), np.ones((3, 3), np.uint8)
            inner &= cv2.dilate(d32, ones) - cv2.erode(d32, ones) < 0.005
            ys, xs = np.nonzero(inner)
            px = np.stack([xs, ys], 1).astype(float)
            hit = raycast_depth(seq.K_full[k], seq.T_cam_obj[k], tris, px)
            np.testing.assert_allclose(depth[ys, xs], hit, rtol=0, atol=PNG_DEPTH_TOL_M)
            wrong = raycast_depth(seq.K_full[k], ref.T_cam_obj[k], tris, px)
            assert np.mean(np.abs(wrong - depth[ys, xs]) > 10 * PNG_DEPTH_TOL_M) > 0.2  # the check can tell
            checked += len(px)
    assert checked > 100
    with pytest.raises(ValueError, match="move_deg must be in"):
        plan_relit(SPEC, 5, 1, move_deg=95.0)
