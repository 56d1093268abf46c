"""Build a whole rendered capture of one object in the OnePose layout: a reference and a test sequence.

Per object folder ``<out>/<dir_name>/``: ``box3d_corners.txt`` (object frame, m), ``model.ply`` (the object's
mesh in the object frame, m, for ADD metrics), ``diameter.txt`` (m), ``render.json`` (spec, seed, per-sequence
scene choices). Per sequence ``<name>-1`` (reference) and ``<name>-2`` (test), written by ``data/onepose.py``:
``color/`` 512x512 crops around the projected box (SPEC 4) with ``intrin_ba/`` K_crop, ``poses_ba/`` T_cam_obj,
``color_full/`` full frames with ``intrin/`` K, ``reproj_box/`` projected corners, and for checking
``depth/`` (full frame, uint16 PNG, depth_m = png / 10000, 0 = nothing or beyond 6.5535 m) and ``mask/``
(full frame, uint8 PNG 0/255, the visible part of the object: occluders excluded); with
``CaptureConfig.crop_depth`` also ``depth_crop/`` and ``mask_crop/`` (the same at the crops, K_crop).

The test sequence differs from the reference one in background, lighting and camera path.

``relight_capture`` writes another kind of folder: re-renders of the reference sequence (``<name>-1-relit<k>``),
the same camera path and frames under other backgrounds, lighting and occluders, so a frame's SfM ground truth
holds in each re-render (training data for lighting-invariant 2D-3D matching, `train.matcher_task`). With
``move_deg`` > 0 the re-renders (``<name>-1-moved<k>``) also move each frame's camera about the object's
vertical axis by a random angle between ``move_deg`` / 2 and ``move_deg`` either way (``move_cameras``): views
between and beside the reference views, as a test sequence has them.
"""

from __future__ import annotations

import json
import os
import time
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from onepose_jax.ops.geometry import project, transform_points

from .objects import ObjectSpec, RenderObject, build_object
from .render import Drawable, Renderer
from .scenes import (
    BACKDROP_PHOTOS,
    BACKGROUNDS,
    HELDOUT_BACKDROPS,
    LABEL_OBJECT,
    LIGHTINGS,
    PathConfig,
    apply_degradation,
    background,
    check_backdrops,
    draw_degradation,
    handheld_path,
    lighting,
    occluder,
)

DEPTH_SCALE = 10000.0  # depth PNG units per metre (0.1 mm)


@dataclass(frozen=True)
class CaptureConfig:
    """How to render captures.

    frames: frames per sequence; full_size: (W, H) of full frames; crop_size: side of the crops; fov_x_deg:
    horizontal field of view of the full frames; supersample: colour anti-aliasing factor; crop_style:
    'reference' (black outside the projected box and the full frame, as the reference's two-stage crop,
    SPEC 4) or 'render' (scene content everywhere); degrade: strength of noise/blur/exposure (0 = none);
    occluder_test / occluder_reference: place a post beside the object in that sequence; path: camera path;
    test_frames: frames of the test sequence (None = ``frames``); crop_depth: also write depth and mask at
    the crops (``depth_crop/``, ``mask_crop/``, zero where a 'reference' crop is black); backdrops: the
    photographs backgrounds and occluders are textured with (``for_split`` gives validation objects the
    held-out pool).
    """

    frames: int = 16
    full_size: tuple[int, int] = (640, 480)
    crop_size: int = 512
    fov_x_deg: float = 60.0
    supersample: int = 1
    crop_style: str = "reference"
    degrade: float = 1.0
    occluder_test: bool = True
    occluder_reference: bool = False
    path: PathConfig = field(default_factory=PathConfig)
    test_frames: int | None = None
    crop_depth: bool = False
    backdrops: tuple[str, ...] = BACKDROP_PHOTOS

    def __post_init__(self) -> None:
        object.__setattr__(self, "backdrops", check_backdrops(self.backdrops))
        if self.frames < 1:
            raise ValueError(f"frames must be >= 1, got {self.frames}")
        if self.test_frames is not None and self.test_frames < 1:
            raise ValueError(f"test_frames must be >= 1 (or None), got {self.test_frames}")
        if self.crop_style not in ("reference", "render"):
            raise ValueError(f"crop_style must be 'reference' or 'render', got {self.crop_style!r}")
        if min(self.full_size) < 16 or self.crop_size < 16:
            raise ValueError(f"images must be at least 16 px, got full {self.full_size}, crop {self.crop_size}")


PRESETS = {
    # the bundled set's preset: 16 views a turn (22.5 degrees apart) for the SfM, 16 test frames
    "default": CaptureConfig(),
    # the same images, half as many (half the time): 12 reference views, 30 degrees apart (wider SfM
    # baselines than 'default'), and 4 test frames (a smoke test of the evaluation); docs/rendering.md
    "small": CaptureConfig(frames=12, test_frames=4),
    # small and clean: for tests and quick looks. 12 reference views, 30 degrees apart, so training and
    # the SfM find pairs in the 10-40 degree band (4 views, 90 degrees apart, gave none); 4 test frames
    "tiny": CaptureConfig(frames=12, test_frames=4, full_size=(160, 120), crop_size=64, supersample=1,
                          degrade=0.0),
}


@dataclass(frozen=True)
class SequencePlan:
    """Scene choices of one sequence (recorded in render.json)."""

    name: str
    background: str
    lighting: str
    occluder: bool
    seed: list[int]
    move_deg: float = 0.0  # re-renders only: each frame's camera moved about the object's vertical axis


def full_intrinsics(config: CaptureConfig) -> np.ndarray:
    """K [3,3] of the full frames: square pixels, principal point at the image centre."""
    w, h = config.full_size
    f = 0.5 * w / np.tan(np.radians(config.fov_x_deg) / 2)
    return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])


def plan_sequences(spec: ObjectSpec, seed: int) -> list[SequencePlan]:
    """Reference and test scene choices: different background and lighting, each drawn from the seed."""
    base = [int(seed), zlib.crc32(spec.name.encode())]
    rng = np.random.default_rng(base)
    bg = rng.choice(len(BACKGROUNDS), size=2, replace=False)
    lt = rng.choice(len(LIGHTINGS), size=2, replace=False)
    return [SequencePlan(f"{spec.name}-{k + 1}", BACKGROUNDS[bg[k]], LIGHTINGS[lt[k]], False, base + [k + 1])
            for k in range(2)]


def _mesh_ply(model: RenderObject, path: Path) -> float:
    """Write the object's mesh (object frame, m) as PLY; returns its diameter (largest vertex distance)."""
    import trimesh

    parts = []
    for mesh, _, T in model.parts:
        parts.append(trimesh.Trimesh(mesh.vertices @ T[:3, :3].T + T[:3, 3], mesh.faces, process=False))
    merged = trimesh.util.concatenate(parts)
    merged.merge_vertices()
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(merged.export(file_type="ply", encoding="binary"))
    tmp.replace(path)
    hull = merged.convex_hull.vertices
    d = np.linalg.norm(hull[:, None] - hull[None], axis=-1)
    return float(d.max())


def _reference_valid(bc, full_size: tuple[int, int]) -> np.ndarray:
    """Crop pixels [S,S] the reference's two-stage crop fills from the image (the rest is black)."""
    w, h = full_size
    return bc.image(np.full((h, w), 255, np.uint8), interpolation=0) > 0


def _depth_png(depth: np.ndarray) -> np.ndarray:
    """Depth [H,W] (m, 0 = nothing) as uint16 PNG levels (DEPTH_SCALE per metre; 0 beyond 6.5535 m)."""
    levels = np.rint(depth.astype(np.float64) * DEPTH_SCALE)
    return np.where(levels <= 65535, levels, 0).astype(np.uint16)


def _mask_png(label: np.ndarray) -> np.ndarray:
    """The object's mask [H,W] from rendered labels: uint8 0/255."""
    return np.where(label == LABEL_OBJECT, 255, 0).astype(np.uint8)


def render_sequence(renderer: Renderer, model: RenderObject, plan: SequencePlan, seq_dir: Path,
                    config: CaptureConfig, *, frames: int | None = None, scene_seed: list[int] | None = None) -> dict:
    """Render and write one sequence of ``frames`` frames (None = ``config.frames``); returns a summary dict
    (frames, scene choices, mean box size).

    ``plan.seed`` draws the camera path, then the scene, lighting and degradations; with ``scene_seed`` those
    come from ``scene_seed`` instead, so two sequences of one ``plan.seed`` share the path exactly."""
    from .arkit import write_intrinsics_txt
    from .crop import crop_from_corners
    from .onepose import write_frame

    rng = np.random.default_rng(plan.seed)
    ext = model.extent
    floor_z = -0.5 * float(ext[2])
    radius = 0.5 * float(np.linalg.norm(ext))
    K = full_intrinsics(config)
    w, h = config.full_size
    fov_y = 2 * np.arctan(0.5 * h / K[1, 1])
    n = config.frames if frames is None else frames
    poses = handheld_path(rng, n, radius=radius, fov_y=fov_y, config=config.path)
    if scene_seed is not None:
        rng = np.random.default_rng(list(scene_seed))
    if plan.move_deg > 0:
        poses = move_cameras(poses, np.random.default_rng(list(plan.seed) + [int(1000 * plan.move_deg)] +
                                                          list(scene_seed or [])), plan.move_deg)
    far_cam = float(np.linalg.norm(poses[:, :3, 3], axis=1).max())
    scene = background(plan.background, rng, floor_z=floor_z, keep_out=far_cam + 0.05, photos=config.backdrops)
    if plan.occluder:
        scene.append(occluder(rng, extent=ext, floor_z=floor_z, photos=config.backdrops))
    light = lighting(plan.lighting, rng)
    obj = [Drawable(m, mat, T, LABEL_OBJECT) for m, mat, T in model.parts]
    drawables = obj + scene
    bg_colour = tuple(float(v) for v in rng.uniform(0.0, 0.3, 3))
    write_intrinsics_txt(seq_dir, K)
    widths = []
    for i, T in enumerate(poses):
        corners_2d, z = project(K, transform_points(T, model.box3d_corners))
        if np.any(z <= 0):
            raise ValueError(f"{plan.name} frame {i}: a box corner lies behind the camera")
        bc = crop_from_corners(corners_2d, config.crop_size)
        K_crop = bc.intrinsics(K)
        full = renderer.render(drawables, K, T, (w, h), light, background=bg_colour, supersample=config.supersample)
        # depth and labels of the crop are read back only when they are written
        crop = renderer.render(drawables, K_crop, T, (config.crop_size, config.crop_size), light,
                               background=bg_colour, supersample=config.supersample, color_only=not config.crop_depth)
        extras = {"depth": _depth_png(full.depth), "mask": _mask_png(full.label)}
        crop_rgb = crop.color
        if config.crop_style == "reference":
            valid = _reference_valid(bc, (w, h))
            crop_rgb = np.where(valid[..., None], crop_rgb, 0).astype(np.uint8)
        if config.crop_depth:
            keep = valid if config.crop_style == "reference" else True
            extras["depth_crop"] = np.where(keep, _depth_png(crop.depth), 0).astype(np.uint16)
            extras["mask_crop"] = np.where(keep, _mask_png(crop.label), 0).astype(np.uint8)
        deg = draw_degradation(rng, config.degrade)
        full_rgb = apply_degradation(full.color, deg, rng)
        crop_rgb = apply_degradation(crop_rgb, deg, rng, pixel_scale=float(K_crop[0, 0] / K[0, 0]))
        write_frame(seq_dir, i, crop_rgb[..., ::-1], K_crop, T, image_full=full_rgb[..., ::-1], K_full=K,
                    reproj_box=corners_2d, extras=extras)
        widths.append(float(bc.box[2] - bc.box[0]))
    return {"sequence": plan.name, "frames": int(len(poses)), "background": plan.background,
            "lighting": plan.lighting, "occluder": plan.occluder, "mean_box_width_px": float(np.mean(widths))}


def move_cameras(poses: np.ndarray, rng: np.random.Generator, move_deg: float) -> np.ndarray:
    """T_cam_obj [n,4,4] with each camera turned about the object frame's z axis (up, through the origin) by
    an angle drawn uniformly from [move_deg / 2, move_deg], its sign at random: the camera keeps its distance,
    height and view of the object centre, and sees the object from another side."""
    if not 0 < move_deg <= 90:
        raise ValueError(f"move_deg must be in (0, 90], got {move_deg}")
    n = len(poses)
    angle = np.radians(rng.uniform(0.5 * move_deg, move_deg, n)) * rng.choice([-1.0, 1.0], n)
    c, s = np.cos(angle), np.sin(angle)
    turn = np.tile(np.eye(4), (n, 1, 1))  # R_z(-angle) on the object side: the camera centre turns by +angle
    turn[:, 0, 0], turn[:, 0, 1], turn[:, 1, 0], turn[:, 1, 1] = c, s, -s, c
    return poses @ turn


def plan_relit(spec: ObjectSpec, seed: int, variants: int, *,
               move_deg: float = 0.0) -> list[tuple[SequencePlan, list[int]]]:
    """(plan, scene seed) of each of ``variants`` re-renders of the reference sequence of ``plan_sequences``: the
    plan keeps the reference's path seed; background and lighting differ from the reference's (cycling
    through the others from a seeded start), each has an occluder with probability 1/2, and its own scene
    seed. With ``move_deg`` > 0 the cameras are moved too (``move_cameras``; sequences ``-moved<k>``, other
    scene seeds than the ``-relit<k>`` ones). Deterministic in (spec name, seed, move_deg)."""
    if variants < 1:
        raise ValueError(f"variants must be >= 1, got {variants}")
    if move_deg < 0 or move_deg > 90:
        raise ValueError(f"move_deg must be in [0, 90], got {move_deg}")
    ref = plan_sequences(spec, seed)[0]
    rng = np.random.default_rng(ref.seed + [0] if move_deg == 0 else ref.seed + [0, int(1000 * move_deg)])
    bgs = [b for b in BACKGROUNDS if b != ref.background]
    lts = [t for t in LIGHTINGS if t != ref.lighting]
    b0, l0 = int(rng.integers(len(bgs))), int(rng.integers(len(lts)))
    kind, base = ("relit", 100) if move_deg == 0 else ("moved", 200)
    return [(SequencePlan(f"{ref.name}-{kind}{k + 1}", bgs[(b0 + k) % len(bgs)], lts[(l0 + k) % len(lts)],
                          bool(rng.random() < 0.5), ref.seed, float(move_deg)), ref.seed + [base + k + 1])
            for k in range(variants)]


def relight_capture(spec: ObjectSpec, obj_dir: str | Path, *, seed: int, variants: int,
                    config: CaptureConfig = PRESETS["default"], renderer: Renderer | None = None,
                    move_deg: float = 0.0) -> dict:
    """Write ``variants`` re-renders of the reference sequence of ``render_capture(spec, seed=seed,
    config=config)`` into ``obj_dir`` as sequences ``<name>-1-relit<k>`` (``plan_relit``), with the object's
    box and a render.json; same files as the reference for poses and intrinsics, other images, depth and
    masks. With ``move_deg`` > 0, sequences ``<name>-1-moved<k>`` whose cameras are moved (their own poses,
    crops and intrinsics; same frame names). Returns a summary dict as ``render_capture``'s."""
    from .onepose import write_box

    obj_dir = Path(obj_dir)
    obj_dir.mkdir(parents=True, exist_ok=True)
    model = build_object(spec)
    plans = plan_relit(spec, seed, variants, move_deg=move_deg)
    own = renderer is None
    renderer = Renderer() if own else renderer
    try:
        write_box(obj_dir, model.box3d_corners)
        seqs = [render_sequence(renderer, model, p, obj_dir / p.name, config, scene_seed=s) for p, s in plans]
    finally:
        if own:
            renderer.release()
    meta = {"spec": asdict(spec), "seed": int(seed), "textured": spec.textured, "extent_m": model.extent.tolist(),
            "config": asdict(config), "relit_of": asdict(plan_sequences(spec, seed)[0]),
            "sequences": [dict(asdict(p), scene_seed=s) for p, s in plans]}
    tmp = obj_dir / "render.json.tmp"
    tmp.write_text(json.dumps(meta, indent=1, sort_keys=True))
    tmp.replace(obj_dir / "render.json")
    return {"object": obj_dir.name, "extent_m": [round(v, 4) for v in model.extent.tolist()], "sequences": seqs}


def object_dir_name(index: int, spec: ObjectSpec) -> str:
    """OnePose-style object folder name ``<4-digit id>-<name>-<category>``."""
    return f"{index:04d}-{spec.name}-{'textured' if spec.textured else 'lowtexture'}"


def render_capture(spec: ObjectSpec, obj_dir: str | Path, *, seed: int, config: CaptureConfig = PRESETS["default"],
                   renderer: Renderer | None = None) -> dict:
    """Render the reference (``<name>-1``) and test (``<name>-2``) sequences of ``spec`` into ``obj_dir``.

    Deterministic: the same spec, seed and config give byte-identical files. Returns a summary dict.
    """
    from .onepose import write_box

    obj_dir = Path(obj_dir)
    obj_dir.mkdir(parents=True, exist_ok=True)
    model = build_object(spec)
    plans = plan_sequences(spec, seed)
    plans = [replace(plans[0], occluder=config.occluder_reference), replace(plans[1], occluder=config.occluder_test)]
    own = renderer is None
    renderer = Renderer() if own else renderer
    try:
        write_box(obj_dir, model.box3d_corners)
        diameter = _mesh_ply(model, obj_dir / "model.ply")
        (obj_dir / "diameter.txt").write_text(f"{diameter!r}\n")
        counts = [config.frames, config.frames if config.test_frames is None else config.test_frames]
        seqs = [render_sequence(renderer, model, p, obj_dir / p.name, config, frames=n)
                for p, n in zip(plans, counts, strict=True)]
    finally:
        if own:
            renderer.release()
    meta = {"spec": asdict(spec), "seed": int(seed), "textured": spec.textured, "extent_m": model.extent.tolist(),
            "diameter_m": diameter, "config": asdict(config), "sequences": [asdict(p) for p in plans]}
    tmp = obj_dir / "render.json.tmp"
    tmp.write_text(json.dumps(meta, indent=1, sort_keys=True))
    tmp.replace(obj_dir / "render.json")
    return {"object": obj_dir.name, "extent_m": [round(v, 4) for v in model.extent.tolist()], "sequences": seqs}


def cpu_count() -> int:
    """The CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


# Measured on Mesa llvmpipe (docs/rendering.md): CPU seconds per rendered pixel of a frame (full frame plus
# crop, degraded, four PNGs written), per object (mesh, PLY, textures), and to start a worker process
# (imports of trimesh/scipy, cv2, moderngl and an EGL context).
_CPU_S_PER_PIXEL = 2.1e-7
_CPU_S_PER_OBJECT = 0.1
_CPU_S_PER_WORKER = 1.5


def auto_jobs(n_objects: int, config: CaptureConfig) -> int:
    """Worker processes worth starting for ``n_objects`` objects: one per CPU, fewer when the work is so
    small that starting workers costs more than they save (``tiny`` sets render fastest in one process)."""
    w, h = config.full_size
    frames = config.frames + (config.frames if config.test_frames is None else config.test_frames)
    work = n_objects * (_CPU_S_PER_OBJECT + frames * (w * h + config.crop_size ** 2) * _CPU_S_PER_PIXEL)
    # k workers pay off when work / k + start-up < work, i.e. work > start-up * k / (k - 1) >= 2 start-ups
    return max(1, min(cpu_count(), n_objects, int(work // (2 * _CPU_S_PER_WORKER))))


_WORKER_RENDERER: Renderer | None = None  # one EGL context per worker process, made on its first object


def _worker_init(raster_threads: int) -> None:
    # Mesa's llvmpipe starts one raster thread per CPU in every process; with one process per CPU that
    # oversubscribes the machine. A value the user set wins. Thread counts do not change the pixels.
    os.environ.setdefault("LP_NUM_THREADS", str(raster_threads))


def _render_timed(spec: ObjectSpec, obj_dir: Path, seed: int, config: CaptureConfig,
                  renderer: Renderer | None = None, relight: int = 0, move_deg: float = 0.0) -> dict:
    global _WORKER_RENDERER
    if renderer is None:
        if _WORKER_RENDERER is None:
            _WORKER_RENDERER = Renderer()
        renderer = _WORKER_RENDERER
    t0 = time.perf_counter()
    if relight:
        summary = relight_capture(spec, obj_dir, seed=seed, variants=relight, config=config, renderer=renderer,
                                  move_deg=move_deg)
    else:
        summary = render_capture(spec, obj_dir, seed=seed, config=config, renderer=renderer)
    summary["seconds"] = round(time.perf_counter() - t0, 2)
    return summary


def for_split(config: CaptureConfig, split: str) -> CaptureConfig:
    """The config an object of `split` is rendered with: validation objects get the held-out backdrop pool
    (`HELDOUT_BACKDROPS`, photographs no training input uses) unless `config` names its own pool."""
    if split == "val" and config.backdrops == BACKDROP_PHOTOS:
        return replace(config, backdrops=HELDOUT_BACKDROPS)
    return config


def render_set(objects: Sequence[BundledObject], out: str | Path, *, seed: int,
               config: CaptureConfig = PRESETS["default"], jobs: int | None = None,
               relight: int = 0, move_deg: float = 0.0) -> Iterator[tuple[BundledObject, dict]]:
    """Render objects into ``out/<dir_name>`` with ``jobs`` processes (None = ``auto_jobs``); with ``relight``
    > 0, ``relight`` re-renders of each one's reference sequence instead (``relight_capture``; ``move_deg``
    > 0 moves their cameras).

    Yields (object, summary dict with 'seconds') in the order of ``objects``, each as soon as it and all
    before it are done. Every object's files depend only on its spec, the seed and the config (the scene
    seeds come from the seed and the object's name, ``plan_sequences``), so the files are the same for any
    number of jobs. Worker processes are spawned (an EGL context does not survive a fork).
    """
    out = Path(out)
    jobs = auto_jobs(len(objects), config) if jobs is None else int(jobs)
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    jobs = min(jobs, len(objects))
    if jobs <= 1:
        with Renderer() as renderer:
            for obj in objects:
                yield obj, _render_timed(obj.spec, out / obj.dir_name, seed, for_split(config, obj.split), renderer,
                                         relight, move_deg)
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    threads = max(1, cpu_count() // jobs)
    with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn"), initializer=_worker_init,
                             initargs=(threads,)) as pool:
        futures = [pool.submit(_render_timed, obj.spec, out / obj.dir_name, seed, for_split(config, obj.split),
                               None, relight, move_deg) for obj in objects]
        try:
            for obj, fut in zip(objects, futures, strict=True):
                yield obj, fut.result()
        finally:
            for fut in futures:
                fut.cancel()


BUNDLED = Path(__file__).resolve().parent / "bundled"


@dataclass(frozen=True)
class BundledObject:
    """One object of a bundled set: its OnePose folder id, split ('train' or 'val') and spec."""

    id: int
    split: str
    spec: ObjectSpec

    @property
    def dir_name(self) -> str:
        return object_dir_name(self.id, self.spec)


@dataclass(frozen=True)
class BundledSet:
    """A bundled object set (``data/bundled/<name>.json``): objects with their split, default seed and preset."""

    name: str
    seed: int
    preset: str
    objects: tuple[BundledObject, ...]

    def split(self, which: str) -> list[BundledObject]:
        """The objects of one split ('train' or 'val')."""
        return [o for o in self.objects if o.split == which]

    def render(self, obj: BundledObject, obj_dir: str | Path, renderer: Renderer | None = None) -> dict:
        """Render one of the set's objects into `obj_dir` exactly as `onepose render` does (the set's seed
        and preset, `for_split`); returns `render_capture`'s summary."""
        config = for_split(PRESETS[self.preset], obj.split)
        return render_capture(obj.spec, obj_dir, seed=self.seed, config=config, renderer=renderer)


def load_bundled(name: str = "default") -> BundledSet:
    """Read ``data/bundled/<name>.json``; errors name the file and the bad entry."""
    path = BUNDLED / f"{name}.json"
    if not path.is_file():
        known = sorted(p.stem for p in BUNDLED.glob("*.json"))
        raise FileNotFoundError(f"no bundled set {name!r} ({path} missing); known sets: {known}")
    raw = json.loads(path.read_text())
    objects, seen = [], set()
    for k, entry in enumerate(raw["objects"]):
        entry = dict(entry)
        try:
            oid, split = int(entry.pop("id")), entry.pop("split")
            for key in ("aspect", "color"):
                if key in entry:
                    entry[key] = tuple(float(v) for v in entry[key])
            spec = ObjectSpec(**entry)
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{path}: object entry {k}: {err}") from err
        if split not in ("train", "val"):
            raise ValueError(f"{path}: object {spec.name!r}: split must be 'train' or 'val', got {split!r}")
        if spec.name in seen or oid in {o.id for o in objects}:
            raise ValueError(f"{path}: duplicate object name or id at entry {k} ({spec.name!r}, {oid})")
        seen.add(spec.name)
        objects.append(BundledObject(oid, split, spec))
    return BundledSet(raw["name"], int(raw["seed"]), raw["preset"], tuple(objects))
