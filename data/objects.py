"""Object library for rendered captures: vendored meshes, procedural shapes, composites and their textures.

Every object lives in its own frame: metres, z up, the annotated 3D box axis-aligned and centred on the
origin (the OnePose convention, SPEC 5: corners at ±extent/2), its largest extent equal to ``size_m``.
Photo textures are real photographs shipped with scikit-image (licences in ``PHOTO_LICENSES`` for the training
pool and ``HELDOUT_PHOTO_LICENSES`` for the photographs kept for evaluation); meshes and
their textures are vendored in ``data/assets`` (licences in ``data/assets/LICENSES.md``).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

import numpy as np

from .render import Material, Mesh

ASSETS = Path(__file__).resolve().parent / "assets"

# skimage.data photographs used as textures, with the licence stated in skimage's docstrings (0.26).
PHOTO_LICENSES = {
    "astronaut": "public domain (NASA)",
    "brick": "CC0 (CC0Textures, Bricks25)",
    "camera": "CC0 (photographer Lav Varshney)",
    "chelsea": "CC0 (photographer Stefan van der Walt)",
    "coffee": "CC0 (photographer Rachel Michetti)",
    "grass": "CC0 (DeviantArt linolafett, Grass-01)",
    "gravel": "CC0 (CC0Textures, Gravel04)",
    "hubble_deep_field": "public domain (NASA)",
    "rocket": "public domain (SpaceX)",
    "retina": "CC0 (Mikael Haggstrom, Wikimedia)",
    "clock": "public domain (photographer Stefan van der Walt)",
}

# skimage.data photographs kept for evaluation only: textures and backgrounds of the bundled validation
# objects (`data/scenes.HELDOUT_BACKDROPS`) and the evaluation homographies (`data.homography.EVAL_PHOTOS`).
# No training input uses them (tests/train/test_loftr_data.py checks it).
HELDOUT_PHOTO_LICENSES = {
    "cell": "CC0 (Paul Mueller, quantitative phase image)",
    "microaneurysms": "CC0 (Andreas Maier, HRF fundus image database)",
    "coins": "no known copyright restrictions (Brooklyn Museum collection)",
    "immunohistochemistry": "no known copyright restrictions (CMMI microscopy photograph)",
    "text": "no known copyright restrictions, public domain (Wikipedia File:Corner.png)",
}
ALL_PHOTOS = {**PHOTO_LICENSES, **HELDOUT_PHOTO_LICENSES}

# Vendored meshes: file, own texture (or None), rotation of the file's axes into z-up (degrees about x),
# shading ('smooth' normals averaged over coincident vertices, 'flat' per face).
MESH_ASSETS = {
    "duck": ("duck.obj", "duckCM.png", 90.0, "smooth"),
    "bunny": ("bunny.obj", None, 90.0, "smooth"),
    "mug": ("mug.obj", None, 0.0, "smooth"),
    "blob000": ("blob000.obj", None, 0.0, "smooth"),
    "blob001": ("blob001.obj", None, 0.0, "smooth"),
    "domino": ("domino.obj", "domino.jpg", 0.0, "flat"),
    "jenga": ("jenga.obj", "jenga.jpg", 0.0, "flat"),
}

SHAPES = ("box", "cylinder", "sphere", "bottle", "mug", "lamp", "toy")


@dataclass(frozen=True)
class ObjectSpec:
    """What to build.

    shape: one of ``SHAPES`` (procedural / composite) or ``mesh:<name>`` with a name from ``MESH_ASSETS``.
    size_m: largest extent of the annotated box, metres (5-30 cm). aspect: relative extents (x, y, z) of
    procedural shapes. texture: 'asset' (the mesh's own UV texture), 'photo:<name>' (a real photograph),
    'lowtex:<name>' (the photograph blurred and flattened to faint shading) or 'plain' (uniform colour).
    color: RGB albedo in [0,1] multiplying the texture.
    """

    name: str
    shape: str
    size_m: float
    texture: str = "plain"
    aspect: tuple[float, float, float] = (1.0, 1.0, 1.0)
    color: tuple[float, float, float] = (0.8, 0.8, 0.8)

    def __post_init__(self) -> None:
        if not 0.05 <= self.size_m <= 0.30:
            raise ValueError(f"object {self.name!r}: size_m must be in [0.05, 0.30] m, got {self.size_m}")
        if self.shape not in SHAPES and not (self.shape.startswith("mesh:") and self.shape[5:] in MESH_ASSETS):
            raise ValueError(f"object {self.name!r}: unknown shape {self.shape!r}; use one of {SHAPES} or "
                             f"mesh:<{'|'.join(MESH_ASSETS)}>")
        kind, _, arg = self.texture.partition(":")
        if kind in ("photo", "lowtex"):
            if arg not in ALL_PHOTOS:
                raise ValueError(f"object {self.name!r}: unknown photo {arg!r}; use one of {sorted(ALL_PHOTOS)}")
        elif self.texture == "asset":
            if not self.shape.startswith("mesh:") or MESH_ASSETS[self.shape[5:]][1] is None:
                raise ValueError(f"object {self.name!r}: texture 'asset' needs a mesh with its own texture")
        elif self.texture != "plain":
            raise ValueError(f"object {self.name!r}: texture must be 'asset', 'photo:<name>', 'lowtex:<name>' "
                             f"or 'plain', got {self.texture!r}")
        if len(self.aspect) != 3 or min(self.aspect) <= 0:
            raise ValueError(f"object {self.name!r}: aspect must be three positive numbers, got {self.aspect}")

    @property
    def textured(self) -> bool:
        """True for photo or asset textures, False for low-texture and plain objects."""
        return self.texture == "asset" or self.texture.startswith("photo:")


@dataclass
class RenderObject:
    """A built object: parts (mesh, material, T_obj_part [4,4]) in the object frame and its annotated box.

    extent [3]: box side lengths (m); box3d_corners [8,3]: corners at ±extent/2 in the OnePose order.
    """

    spec: ObjectSpec
    parts: list[tuple[Mesh, Material, np.ndarray]]
    extent: np.ndarray
    box3d_corners: np.ndarray = field(repr=False)


def box_corners(extent: np.ndarray) -> np.ndarray:
    """Corners [8,3] of the axis-aligned box ±extent/2, in the order the OnePose layout writes them."""
    from .arkit import box_corners_from_extents  # the reference corner order (get_bbox3d)

    return np.asarray(box_corners_from_extents(np.asarray(extent, np.float64)), np.float64)


@cache
def load_photo(name: str) -> np.ndarray:
    """A real photograph from scikit-image as uint8 [h,w,3] RGB (greyscale ones replicated); cached."""
    if name not in ALL_PHOTOS:
        raise ValueError(f"unknown photo {name!r}; use one of {sorted(ALL_PHOTOS)}")
    import skimage.data

    image = np.asarray(getattr(skimage.data, name)())
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)
    image = np.ascontiguousarray(image[..., :3]).astype(np.uint8)
    image.setflags(write=False)
    return image


@cache
def low_texture(name: str) -> np.ndarray:
    """The photograph blurred (sigma 1/20 of its width) and flattened to ±8 % around its mean: faint shading."""
    import cv2

    photo = load_photo(name).astype(np.float32)
    blurred = cv2.GaussianBlur(photo, (0, 0), sigmaX=photo.shape[1] / 20.0)
    grey = blurred.mean(axis=2, keepdims=True)
    flat = 0.85 + 0.08 * (grey - grey.mean()) / max(float(grey.std()), 1.0)
    out = np.clip(np.repeat(flat, 3, axis=2) * 255.0, 0, 255).astype(np.uint8)
    out.setflags(write=False)
    return out


@cache
def _asset_texture(filename: str) -> np.ndarray:
    import cv2

    path = ASSETS / filename
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FileNotFoundError(f"texture {path} is missing or not an image")
    image = np.ascontiguousarray(image[..., ::-1])
    image.setflags(write=False)
    return image


def _flat_mesh(vertices: np.ndarray, faces: np.ndarray, uvs: np.ndarray | None = None) -> Mesh:
    """Mesh with one normal per face (sharp edges): vertices are unrolled per face corner."""
    tri = vertices[faces]  # [F,3,3]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    uv = np.zeros((faces.size, 2)) if uvs is None else uvs[faces].reshape(-1, 2)
    return Mesh(tri.reshape(-1, 3), np.repeat(n, 3, axis=0), uv, np.arange(faces.size).reshape(-1, 3))


def _smooth_mesh(vertices: np.ndarray, faces: np.ndarray, uvs: np.ndarray | None = None) -> Mesh:
    """Mesh with area-weighted normals averaged over coincident vertices (UV seams do not show)."""
    keys = np.round(vertices / 1e-6).astype(np.int64)
    _, group = np.unique(keys, axis=0, return_inverse=True)
    group = group.reshape(-1)
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = twice the area: area weighting
    acc = np.zeros((group.max() + 1, 3))
    for k in range(3):
        np.add.at(acc, group[faces[:, k]], fn)
    n = acc[group]
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    uv = np.zeros((len(vertices), 2)) if uvs is None else uvs
    return Mesh(vertices, n, uv, faces)


def _rot_x(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _pose(t=(0.0, 0.0, 0.0), R=None) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = t
    return T


def _load_asset(name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, str]:
    import trimesh

    filename, tex, rot_deg, shading = MESH_ASSETS[name]
    path = ASSETS / filename
    if not path.exists():
        raise FileNotFoundError(f"mesh asset {path} is missing")
    tm = trimesh.load(str(path), force="mesh", process=False)
    uv = getattr(tm.visual, "uv", None)
    verts = np.asarray(tm.vertices, np.float64) @ _rot_x(rot_deg).T
    return verts, np.asarray(tm.faces, np.int64), None if uv is None else np.asarray(uv, np.float64), shading


def _material(spec: ObjectSpec) -> Material:
    albedo = tuple(spec.color)
    tex_scale = spec.size_m  # reset to metres once the object is scaled (build_object)
    kind, _, arg = spec.texture.partition(":")
    if kind == "photo":
        return Material("triplanar", albedo, load_photo(arg), tex_scale=tex_scale, specular=0.08)
    if kind == "lowtex":
        return Material("triplanar", albedo, low_texture(arg), tex_scale=tex_scale, specular=0.15)
    if kind == "asset":
        return Material("uv", albedo, _asset_texture(MESH_ASSETS[spec.shape[5:]][1]), specular=0.05)
    return Material("uniform", albedo, specular=0.2)


def _procedural(spec: ObjectSpec) -> list[tuple[Mesh, Material, np.ndarray]]:
    import trimesh

    a = np.asarray(spec.aspect, np.float64) / max(spec.aspect)  # unit-size shape; scaled to size_m later
    mat = _material(spec)
    # A second colour for composite parts: the albedo rotated in RGB, fixed by the object's name.
    hue = np.roll(np.asarray(spec.color), 1 + zlib.crc32(spec.name.encode()) % 2)
    plain2 = Material("uniform", tuple(0.3 + 0.6 * hue), specular=0.3)
    if spec.shape == "box":
        m = trimesh.creation.box(extents=a)
        return [(_flat_mesh(m.vertices, m.faces), mat, np.eye(4))]
    if spec.shape == "cylinder":
        m = trimesh.creation.cylinder(radius=0.5, height=1.0, sections=64)
        v = m.vertices * a
        return [(_smooth_cyl(v, m.faces), mat, np.eye(4))]
    if spec.shape == "sphere":
        m = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
        return [(_smooth_mesh(m.vertices * a, m.faces), mat, np.eye(4))]
    if spec.shape == "bottle":  # body cylinder, shoulder sphere, neck cylinder
        body = trimesh.creation.cylinder(radius=0.3, height=0.6, sections=64)
        shoulder = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
        neck = trimesh.creation.cylinder(radius=0.1, height=0.3, sections=32)
        return [(_smooth_cyl(body.vertices, body.faces), mat, _pose((0, 0, 0.3))),
                (_smooth_mesh(shoulder.vertices * [1, 1, 0.5], shoulder.faces), mat, _pose((0, 0, 0.6))),
                (_smooth_cyl(neck.vertices, neck.faces), plain2, _pose((0, 0, 0.85)))]
    if spec.shape == "mug":  # cup cylinder and a torus handle
        cup = trimesh.creation.cylinder(radius=0.35, height=0.9, sections=64)
        handle = trimesh.creation.torus(major_radius=0.22, minor_radius=0.06, major_sections=48, minor_sections=16)
        return [(_smooth_cyl(cup.vertices, cup.faces), mat, _pose((0, 0, 0.45))),
                (_smooth_mesh(handle.vertices, handle.faces), plain2, _pose((0.4, 0, 0.45), _rot_x(90.0)))]
    if spec.shape == "lamp":  # flat base box, pole cylinder, sphere shade
        base = trimesh.creation.box(extents=(0.6, 0.6, 0.1))
        pole = trimesh.creation.cylinder(radius=0.05, height=0.6, sections=32)
        shade = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
        return [(_flat_mesh(base.vertices, base.faces), mat, _pose((0, 0, 0.05))),
                (_smooth_cyl(pole.vertices, pole.faces), plain2, _pose((0, 0, 0.4))),
                (_smooth_mesh(shade.vertices, shade.faces), mat, _pose((0, 0, 0.7)))]
    if spec.shape == "toy":  # box body with a ball on top and a cylinder "nose"
        body = trimesh.creation.box(extents=(0.7, 0.5, 0.5))
        head = trimesh.creation.icosphere(subdivisions=3, radius=0.22)
        nose = trimesh.creation.cylinder(radius=0.08, height=0.3, sections=32)
        return [(_flat_mesh(body.vertices, body.faces), mat, _pose((0, 0, 0.25))),
                (_smooth_mesh(head.vertices, head.faces), plain2, _pose((0.15, 0, 0.72))),
                (_smooth_cyl(nose.vertices, nose.faces), plain2,
                 _pose((0.45, 0, 0.3), np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0.0]])))]
    raise ValueError(f"unknown procedural shape {spec.shape!r}")


def _smooth_cyl(vertices: np.ndarray, faces: np.ndarray) -> Mesh:
    """Cylinder: smooth sides, flat caps (faces whose normal is nearly ±z are kept flat)."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
    cap = np.abs(fn[:, 2]) > 0.99
    side = _smooth_mesh(vertices, faces[~cap])
    caps = _flat_mesh(vertices, faces[cap])
    n_side = len(side.vertices)
    return Mesh(np.concatenate([side.vertices, caps.vertices]), np.concatenate([side.normals, caps.normals]),
                np.zeros((n_side + len(caps.vertices), 2)), np.concatenate([side.faces, caps.faces + n_side]))


def _bounds(parts) -> tuple[np.ndarray, np.ndarray]:
    pts = [(T[:3, :3] @ m.vertices.T.astype(np.float64)).T + T[:3, 3] for m, _, T in parts]
    allp = np.concatenate(pts)
    return allp.min(axis=0), allp.max(axis=0)


def build_object(spec: ObjectSpec) -> RenderObject:
    """Build the parts of ``spec`` in the object frame, scaled so the largest box extent is ``spec.size_m``.

    Deterministic: the same spec always gives the same meshes, materials and box.
    """
    if spec.shape.startswith("mesh:"):
        verts, faces, uvs, shading = _load_asset(spec.shape[5:])
        verts = verts * (np.asarray(spec.aspect) / max(spec.aspect))
        mesh = (_flat_mesh if shading == "flat" else _smooth_mesh)(verts, faces, uvs)
        parts = [(mesh, _material(spec), np.eye(4))]
    else:
        parts = _procedural(spec)
    lo, hi = _bounds(parts)
    scale = spec.size_m / float((hi - lo).max())
    centre = 0.5 * (lo + hi)
    # Scale and centre into metres: vertices are rescaled in place of a scaling pose, so every
    # T_obj_part stays rigid (translation scaled), and triplanar texture scales follow the size.
    placed = []
    for mesh, mat, T in parts:
        m = Mesh(mesh.vertices * scale, mesh.normals, mesh.uvs, mesh.faces)
        T2 = T.copy()
        T2[:3, 3] = (T[:3, 3] - centre) * scale
        if mat.mode == "triplanar":
            # one photo repeat spans the object's largest extent
            mat = Material(mat.mode, mat.albedo, mat.texture, tex_scale=spec.size_m, specular=mat.specular,
                           shininess=mat.shininess)
        placed.append((m, mat, T2))
    lo2, hi2 = _bounds(placed)
    extent = hi2 - lo2
    return RenderObject(spec=spec, parts=placed, extent=extent, box3d_corners=box_corners(extent))
