"""Scene pieces around one object: backgrounds, lighting, hand-held camera paths, occluders, degradations.

Frames: the world frame is the object frame (metres, z up, object box centred on the origin); the support
plane lies at the bottom of the object box, z = -extent_z / 2. Camera poses are ``T_cam_world`` [4,4] in the
OpenCV convention (x right, y down, z forward), so they are also ``T_cam_obj``.
Every random choice takes an explicit ``numpy.random.Generator``: the same seed gives the same scene.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .objects import ALL_PHOTOS, HELDOUT_PHOTO_LICENSES, PHOTO_LICENSES, load_photo
from .render import Drawable, Lighting, Material, Mesh

LABEL_OBJECT, LABEL_BACKGROUND, LABEL_OCCLUDER = 1, 2, 3
BACKGROUNDS = ("plane", "room", "clutter")
LIGHTINGS = ("studio", "warm", "dim", "bright", "coloured")
BACKDROP_PHOTOS = tuple(sorted(PHOTO_LICENSES))  # backgrounds of training objects (and the default)
HELDOUT_BACKDROPS = tuple(sorted(HELDOUT_PHOTO_LICENSES))  # backgrounds of validation objects, never trained on


def check_backdrops(photos) -> tuple[str, ...]:
    """A non-empty pool of known photograph names, as a tuple."""
    photos = tuple(str(p) for p in photos)
    unknown = sorted(set(photos) - set(ALL_PHOTOS))
    if not photos or unknown:
        raise ValueError(f"backdrop photos must be a non-empty subset of {sorted(ALL_PHOTOS)}; got {photos}")
    return photos


def _quad(size_x: float, size_y: float) -> Mesh:
    """Quad [-sx/2, sx/2] x [-sy/2, sy/2] in the part's z = 0 plane, normal +z."""
    hx, hy = size_x / 2, size_y / 2
    v = np.array([[-hx, -hy, 0], [hx, -hy, 0], [hx, hy, 0], [-hx, hy, 0]], np.float64)
    return Mesh(v, np.tile([0.0, 0.0, 1.0], (4, 1)), (v[:, :2] + [hx, hy]) / [size_x, size_y],
                np.array([[0, 1, 2], [0, 2, 3]]))


def _box(extents) -> Mesh:
    ex = np.asarray(extents, np.float64) / 2
    signs = np.array([[s0, s1, s2] for s0 in (-1, 1) for s1 in (-1, 1) for s2 in (-1, 1)], np.float64)
    corners = signs * ex
    faces, normals, verts = [], [], []
    for axis in range(3):
        for side in (-1, 1):
            idx = np.nonzero(signs[:, axis] == side)[0]
            ring = idx[[0, 1, 3, 2]]  # the four corners of one face in cyclic order
            base = len(verts)
            verts += list(corners[ring])
            n = np.zeros(3)
            n[axis] = side
            normals += [n] * 4
            faces += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
    verts = np.asarray(verts)
    return Mesh(verts, np.asarray(normals), np.zeros((len(verts), 2)), np.asarray(faces))


def _cylinder(radius: float, height: float, sections: int = 32) -> Mesh:
    a = np.linspace(0, 2 * np.pi, sections, endpoint=False)
    ring = np.stack([radius * np.cos(a), radius * np.sin(a)], axis=1)
    side_v = np.concatenate([np.c_[ring, np.full(sections, -height / 2)], np.c_[ring, np.full(sections, height / 2)]])
    side_n = np.concatenate([np.c_[np.cos(a), np.sin(a), np.zeros(sections)]] * 2)
    i = np.arange(sections)
    j = (i + 1) % sections
    side_f = np.concatenate([np.c_[i, j, j + sections], np.c_[i, j + sections, i + sections]])
    top_c = len(side_v)
    top_v = np.concatenate([[[0, 0, height / 2]], np.c_[ring, np.full(sections, height / 2)]])
    top_f = np.c_[np.full(sections, top_c), top_c + 1 + i, top_c + 1 + j]
    v = np.concatenate([side_v, top_v])
    n = np.concatenate([side_n, np.tile([0.0, 0.0, 1.0], (sections + 1, 1))])
    return Mesh(v, n, np.zeros((len(v), 2)), np.concatenate([side_f, top_f]))


def _pose(t, yaw: float = 0.0, R: np.ndarray | None = None) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) if R is None else R
    T[:3, 3] = t
    return T


def _photo_material(name: str, scale: float, rng: np.random.Generator) -> Material:
    tint = tuple(float(v) for v in rng.uniform(0.75, 1.0, 3))
    return Material("triplanar", tint, load_photo(name), tex_scale=scale, specular=0.02)


def background(kind: str, rng: np.random.Generator, *, floor_z: float, keep_out: float,
               photos: tuple[str, ...] = BACKDROP_PHOTOS) -> list[Drawable]:
    """Static background drawables (label LABEL_BACKGROUND).

    kind: 'plane' (textured support plane), 'room' (plane plus four photo walls), 'clutter' (plane plus random
    photo-textured boxes and cylinders). floor_z: plane height (m); keep_out: radius (m) around the z axis
    kept free of clutter and walls, larger than the camera's farthest distance so nothing blocks the object.
    photos: the pool the floor, wall and clutter photographs are drawn from.
    """
    if kind not in BACKGROUNDS:
        raise ValueError(f"background must be one of {BACKGROUNDS}, got {kind!r}")
    pool = check_backdrops(photos)
    photos = [str(p) for p in rng.choice(pool, size=6)]  # plain str: one cached copy of each photograph
    floor = _photo_material(photos[0], float(rng.uniform(0.15, 0.5)), rng)
    size = 4.0 * keep_out + 2.0
    items = [Drawable(_quad(size, size), floor, _pose((0, 0, floor_z), float(rng.uniform(0, np.pi))),
                      LABEL_BACKGROUND)]
    if kind == "room":
        half = keep_out + float(rng.uniform(0.3, 0.8))
        height = 2.0
        for k in range(4):
            yaw = k * np.pi / 2
            # wall facing the centre: quad normal +z turned to point at the origin
            n_in = -np.array([np.cos(yaw), np.sin(yaw), 0.0])
            up = np.array([0.0, 0.0, 1.0])
            x_axis = np.cross(up, n_in)
            R = np.stack([x_axis, up, n_in], axis=1)
            centre = -n_in * half + [0, 0, floor_z + height / 2]
            mat = _photo_material(photos[1 + k], float(rng.uniform(0.4, 1.2)), rng)
            items.append(Drawable(_quad(2 * half, height), mat, _pose(centre, R=R), LABEL_BACKGROUND))
    elif kind == "clutter":
        for _ in range(int(rng.integers(8, 16))):
            r = keep_out + float(rng.uniform(0.1, 0.8))
            a = float(rng.uniform(0, 2 * np.pi))
            mat = _photo_material(str(rng.choice(pool)), float(rng.uniform(0.1, 0.4)), rng)
            if rng.random() < 0.6:
                ext = rng.uniform(0.05, 0.35, 3)
                mesh = _box(ext)
                h = ext[2]
            else:
                h = float(rng.uniform(0.08, 0.4))
                mesh = _cylinder(float(rng.uniform(0.03, 0.15)), h)
            items.append(Drawable(mesh, mat, _pose((r * np.cos(a), r * np.sin(a), floor_z + h / 2),
                                                   float(rng.uniform(0, np.pi))), LABEL_BACKGROUND))
    return items


def occluder(rng: np.random.Generator, *, extent: np.ndarray, floor_z: float,
             photos: tuple[str, ...] = BACKDROP_PHOTOS) -> Drawable:
    """A post standing on the plane just beside the object (label LABEL_OCCLUDER): it hides part of the
    object from some azimuths of a full turn; its texture is drawn from `photos`."""
    radius_obj = 0.5 * float(np.hypot(extent[0], extent[1]))
    r = radius_obj + float(rng.uniform(0.02, 0.06))
    a = float(rng.uniform(0, 2 * np.pi))
    h = float(rng.uniform(0.8, 1.5)) * float(extent[2])
    mat = _photo_material(str(rng.choice(check_backdrops(photos))), 0.1, rng)
    if rng.random() < 0.5:
        mesh = _cylinder(float(rng.uniform(0.008, 0.02)), h)
    else:
        mesh = _box((float(rng.uniform(0.01, 0.03)), float(rng.uniform(0.02, 0.05)), h))
    return Drawable(mesh, mat, _pose((r * np.cos(a), r * np.sin(a), floor_z + h / 2), a), LABEL_OCCLUDER)


def lighting(kind: str, rng: np.random.Generator) -> Lighting:
    """A lighting set-up: ambient plus one or two directional lights, directions jittered by ``rng``.

    kind: 'studio' (white key and fill), 'warm' (warm sun, cool ambient), 'dim', 'bright', 'coloured'.
    """
    if kind not in LIGHTINGS:
        raise ValueError(f"lighting must be one of {LIGHTINGS}, got {kind!r}")

    def direction(el_lo: float, el_hi: float) -> tuple[float, float, float]:
        az, el = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(el_lo, el_hi))
        return (float(np.cos(el) * np.cos(az)), float(np.cos(el) * np.sin(az)), float(np.sin(el)))

    if kind == "studio":
        return Lighting((0.3, 0.3, 0.3), (direction(40, 70), direction(10, 40)), ((0.65, 0.65, 0.65), (0.3, 0.3, 0.3)))
    if kind == "warm":
        return Lighting((0.22, 0.25, 0.32), (direction(20, 50),), ((0.95, 0.8, 0.6),))
    if kind == "dim":
        return Lighting((0.15, 0.15, 0.15), (direction(30, 80),), ((0.4, 0.4, 0.4),))
    if kind == "bright":
        return Lighting((0.5, 0.5, 0.5), (direction(50, 85), direction(20, 50)), ((0.6, 0.6, 0.6), (0.25, 0.25, 0.25)))
    tint = rng.uniform(0.3, 1.0, 3)
    return Lighting(tuple(float(v) for v in 0.3 * tint[::-1]), (direction(30, 70),), (tuple(float(v) for v in 0.8 * tint),))


def look_at(centre: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """T_cam_world [4,4] of an OpenCV camera at ``centre`` [3] looking at ``target`` [3], world z up,
    rolled by ``roll`` radians about its optical axis."""
    z = np.asarray(target, float) - np.asarray(centre, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-6:  # looking straight down: any horizontal x will do
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    R = np.stack([x, y, z])  # rows: camera axes in world coordinates
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ np.asarray(centre, float)
    return T


@dataclass(frozen=True)
class PathConfig:
    """Hand-held capture path: one full turn in azimuth with slow elevation, distance and roll waves.

    elevation_deg: (low, high) of the elevation wave; distance: (near, far) in multiples of the distance
    at which the object's bounding sphere fills the image height; roll_deg: roll amplitude; jitter_m,
    jitter_deg: per-frame hand shake (position, angles); target_jitter: look-at wander (fraction of the size).
    """

    elevation_deg: tuple[float, float] = (15.0, 55.0)
    distance: tuple[float, float] = (1.1, 1.6)
    roll_deg: float = 12.0
    jitter_m: float = 0.002
    jitter_deg: float = 0.6
    target_jitter: float = 0.08


def handheld_path(rng: np.random.Generator, n: int, *, radius: float, fov_y: float,
                  config: PathConfig = PathConfig()) -> np.ndarray:
    """Camera poses T_cam_world [n,4,4] circling the object once.

    radius: the object's bounding-sphere radius (m); fov_y: vertical field of view (radians).
    The starting azimuth, the phases of the waves and the jitter are drawn from ``rng``.
    """
    if n < 1:
        raise ValueError(f"need at least one frame, got n={n}")
    t = np.arange(n) / n
    a0 = rng.uniform(0, 2 * np.pi)
    direction = rng.choice([-1.0, 1.0])
    ph = rng.uniform(0, 2 * np.pi, 4)
    az = a0 + direction * 2 * np.pi * t + 0.05 * np.sin(2 * np.pi * 3 * t + ph[0])
    e_lo, e_hi = np.radians(config.elevation_deg)
    el = e_lo + (e_hi - e_lo) * 0.5 * (1 + np.sin(2 * np.pi * 2 * t + ph[1]))
    d_fill = radius / np.sin(0.5 * fov_y)
    d_lo, d_hi = config.distance
    dist = d_fill * (d_lo + (d_hi - d_lo) * 0.5 * (1 + np.sin(2 * np.pi * 1.5 * t + ph[2])))
    roll = np.radians(config.roll_deg) * np.sin(2 * np.pi * 2.5 * t + ph[3])
    target_wave = config.target_jitter * radius * np.stack(
        [np.sin(2 * np.pi * f * t + p) for f, p in zip((1.3, 1.7, 2.1), rng.uniform(0, 2 * np.pi, 3), strict=True)], 1)
    poses = np.empty((n, 4, 4))
    for i in range(n):
        centre = dist[i] * np.array([np.cos(el[i]) * np.cos(az[i]), np.cos(el[i]) * np.sin(az[i]), np.sin(el[i])])
        centre = centre + rng.normal(0, config.jitter_m, 3)
        shake = np.radians(rng.normal(0, config.jitter_deg, 3))
        T = look_at(centre, target_wave[i], roll[i] + shake[2])
        T[:3, :3] = _small_rotation(shake[0], shake[1]) @ T[:3, :3]
        T[:3, 3] = -T[:3, :3] @ centre
        poses[i] = T
    return poses


def _small_rotation(rx: float, ry: float) -> np.ndarray:
    cx, sx, cy, sy = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry)
    return np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]]) @ np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])


@dataclass(frozen=True)
class Degradation:
    """Per-frame image degradation drawn once per frame: exposure gain, blur and noise.

    gain: multiplies intensities; gamma: applied after the gain; blur_sigma: Gaussian blur (pixels of the
    image it is applied to, scaled by ``pixel_scale``); motion_px, motion_angle: a linear motion blur;
    noise_sigma: Gaussian noise std in 8-bit levels.
    """

    gain: float = 1.0
    gamma: float = 1.0
    blur_sigma: float = 0.0
    motion_px: float = 0.0
    motion_angle: float = 0.0
    noise_sigma: float = 0.0


def draw_degradation(rng: np.random.Generator, strength: float) -> Degradation:
    """A random Degradation; strength 0 gives the identity, 1 a realistic hand-held range."""
    if strength <= 0:
        return Degradation()
    blur = float(rng.uniform(0, 1.2)) * strength if rng.random() < 0.5 else 0.0
    motion = float(rng.uniform(0, 6)) * strength if rng.random() < 0.3 else 0.0
    return Degradation(gain=float(np.exp(rng.normal(0, 0.25 * strength))), gamma=float(np.exp(rng.normal(0, 0.1 * strength))),
                       blur_sigma=blur, motion_px=motion, motion_angle=float(rng.uniform(0, np.pi)),
                       noise_sigma=float(rng.uniform(0, 4) * strength))


def _tone(x: np.ndarray, deg: Degradation) -> np.ndarray:
    """Exposure gain, clip to [0,1], gamma and scale to 8-bit levels, in place on float32 ``x`` (returned)."""
    np.multiply(x, np.float32(deg.gain), out=x)
    np.clip(x, 0, 1, out=x)
    if deg.gamma != 1.0:
        x **= np.float32(deg.gamma)
    x *= 255.0
    return x


def apply_degradation(image: np.ndarray, deg: Degradation, rng: np.random.Generator | None,
                      pixel_scale: float = 1.0) -> np.ndarray:
    """Degrade a uint8 [H,W,3] image; blur lengths are multiplied by ``pixel_scale`` (crop / full pixels).

    ``rng`` draws the noise; it may be None when ``deg`` adds none (``noise_sigma <= 0``).

    Order: Gaussian blur, motion blur, gain, clip, gamma, noise (8-bit levels), rounding. Without blur the
    tone curve depends on the 8-bit input alone, so it is evaluated on the 256 levels and looked up (the
    same float32 operations, so the same values as evaluating it per pixel).
    """
    import cv2

    if image.dtype != np.uint8 or image.ndim != 3:
        raise ValueError(f"image must be uint8 [H,W,3], got {image.dtype} {image.shape}")
    sigma = deg.blur_sigma * pixel_scale
    length = deg.motion_px * pixel_scale
    if sigma <= 0.05 and length < 1.0:
        levels = _tone(np.arange(256, dtype=np.float32) / 255.0, deg)
        if deg.noise_sigma <= 0:
            return cv2.LUT(image, np.clip(np.rint(levels), 0, 255).astype(np.uint8))
        x = cv2.LUT(image, levels)
    else:
        x = image.astype(np.float32) / 255.0
        if sigma > 0.05:
            x = cv2.GaussianBlur(x, (0, 0), sigmaX=sigma)
        if length >= 1.0:
            k = int(np.ceil(length)) | 1
            kernel = np.zeros((k, k), np.float32)
            c = k // 2
            dx, dy = np.cos(deg.motion_angle) * length / 2, np.sin(deg.motion_angle) * length / 2
            cv2.line(kernel, (int(round(c - dx)), int(round(c - dy))), (int(round(c + dx)), int(round(c + dy))),
                     1.0, 1)
            x = cv2.filter2D(x, -1, kernel / kernel.sum())
        x = _tone(x, deg)
    if deg.noise_sigma > 0:
        noise = rng.standard_normal(x.shape, dtype=np.float32)
        noise *= np.float32(deg.noise_sigma)
        x += noise
    np.rint(x, out=x)
    np.clip(x, 0, 255, out=x)
    return x.astype(np.uint8)
