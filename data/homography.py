"""Homography pairs (training and evaluation of 2D-2D matchers), written as exactly equivalent planar scenes.

A pair is a square patch of a photograph and its warp by a random homography H. So that the depth-based GT of
`train.supervision` and the depth warp of `ops.geometry` apply unchanged, H becomes a planar scene: camera 0
(`K0` = focal S, centred) looks at the fronto-parallel plane z = `PLANE_DEPTH`, camera 1 has the same centre,
rotation R and the upper triangular (possibly skewed) `K1` of the RQ factorisation `H K0 ~ K1 R`; then
`K1 R K0^-1 = H` up to scale and `depth1` is that plane seen from camera 1 (`homography_to_planar`). Pairs are
`data.pair.Pair` values.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np
from onepose_jax.data.pair import Pair

PLANE_DEPTH = 1.0  # depth of the plane of homography pairs in camera 0 (any positive value: t = 0)
#: skimage.data photographs for training homographies / held out for evaluation (licences: docs/match_quality.md)
TRAIN_PHOTOS = ("astronaut", "brick", "grass", "gravel", "rocket", "hubble_deep_field")
# Held out from every training input: neither homography-trained nor among the photographs that rendering uses
# for object textures and backgrounds (data/objects.PHOTO_LICENSES); tests/train/test_loftr_data.py checks it.
EVAL_PHOTOS = ("coins", "immunohistochemistry", "text")


@dataclass(frozen=True)
class HomographyConfig:
    """Random homographies (SuperPoint/LoFTR style), as the quad of image 0 that image 1 shows.

    patch: side of image 0's square in the photo, fraction U(lo, hi) of the photo's shorter side;
    max_angle_deg: rotation U(-a, a); scale: zoom log-uniform in (lo, hi) (> 1 shows a larger region);
    perspective: independent corner displacement U(-p, p) * S; translation: shift U(-t, t) * S.
    """

    patch: tuple[float, float] = (0.5, 1.0)
    max_angle_deg: float = 45.0
    scale: tuple[float, float] = (0.7, 1.4)
    perspective: float = 0.1
    translation: float = 0.15


# ------------------------------------------------------------------------------------------- planar scene


def _rq(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RQ factorisation M = U Q (U upper triangular with positive diagonal, Q orthogonal), via numpy's QR."""
    P = np.eye(3)[::-1]
    Q, U = np.linalg.qr((P @ M).T)
    U, Q = P @ U.T @ P, P @ Q.T
    D = np.diag(np.sign(np.diag(U)))
    return U @ D, D @ Q


def homography_to_planar(H_0to1: np.ndarray, size: int) -> dict:
    """An exactly equivalent planar scene of a homography between two [size, size] images.

    Returns K0, K1 [3, 3], T_cam0_obj = I, T_cam1_obj = [R | 0] [4, 4] and depth0, depth1 [size, size] float64
    (the plane z = PLANE_DEPTH of camera 0; 0 where camera 1's ray misses it), with `K1 R K0^-1 ~ H_0to1`.
    Raises ValueError for a singular H.
    """
    H = np.asarray(H_0to1, np.float64)
    c = (size - 1) / 2.0
    K0 = np.array([[size, 0.0, c], [0.0, size, c], [0.0, 0.0, 1.0]])
    M = H @ K0
    det = np.linalg.det(M)
    if not np.isfinite(det) or abs(det) < 1e-12 * np.abs(M).max() ** 3:
        raise ValueError(f"homography is singular: {H.tolist()}")
    K1, R = _rq(M if det > 0 else -M)  # det K1 > 0, so det R = +1 for the positive-determinant sign
    K1 = K1 / K1[2, 2]
    T1 = np.eye(4)
    T1[:3, :3] = R
    v, u = np.mgrid[:size, :size].astype(np.float64)
    rays1 = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K1).T  # third coordinate 1
    denom = rays1 @ R[:, 2]  # z of the ray in camera 0's frame (the plane normal is camera 0's axis)
    with np.errstate(divide="ignore"):
        depth1 = np.where(denom > 1e-9, PLANE_DEPTH / np.where(denom > 1e-9, denom, 1.0), 0.0)
    return {"K0": K0, "K1": K1, "T_cam0_obj": np.eye(4), "T_cam1_obj": T1,
            "depth0": np.full((size, size), PLANE_DEPTH), "depth1": depth1}


# --------------------------------------------------------------------------------------------------- pairs


@functools.lru_cache(maxsize=16)
def photo_gray(name: str) -> np.ndarray:
    """A scikit-image sample photograph as grayscale float32 [H, W] in [0, 1] (read-only, cached)."""
    import skimage.data

    if not hasattr(skimage.data, name):
        raise ValueError(f"skimage.data has no image {name!r}")
    img = np.asarray(getattr(skimage.data, name)())
    if img.ndim == 3:
        img = cv2.cvtColor(img[..., :3], cv2.COLOR_RGB2GRAY)
    out = img.astype(np.float32) / (255.0 if img.dtype == np.uint8 else max(float(img.max()), 1.0))
    out.setflags(write=False)
    return out


def warp_antialiased(src: np.ndarray, M: np.ndarray, size: int) -> np.ndarray:
    """`cv2.warpPerspective(src, M)` into [size, size] (linear, black outside), after a Gaussian pre-blur
    matched to the minification at the output centre (the blur is symmetric, so no content moves)."""
    inv = np.linalg.inv(M)
    c = np.array([(size - 1) / 2, (size - 1) / 2, 1.0])

    def at(p):
        q = inv @ p
        return q[:2] / q[2]

    J = np.stack([at(c + [1, 0, 0]) - at(c), at(c + [0, 1, 0]) - at(c)], 1)
    f = float(np.sqrt(abs(np.linalg.det(J))))  # source pixels per output pixel
    if f > 1.0:
        s = 0.5 * np.sqrt(f * f - 1.0)
        src = cv2.GaussianBlur(src, (0, 0), sigmaX=s, sigmaY=s, borderType=cv2.BORDER_REFLECT)
    return cv2.warpPerspective(src, M, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                               borderValue=0)


def sample_homography(rng: np.random.Generator, size: int, config: HomographyConfig) -> np.ndarray:
    """Random H [3, 3] image 0 -> image 1 for [size, size] images; image 1's corners see the quad
    `centre + rotation * scale * (corner - centre) + translation + per-corner perspective offsets` of image 0."""
    c = (size - 1) / 2.0
    q = np.array([[0, 0], [size - 1, 0], [size - 1, size - 1], [0, size - 1]], np.float64)
    a = np.radians(rng.uniform(-config.max_angle_deg, config.max_angle_deg))
    s = float(np.exp(rng.uniform(*np.log(config.scale))))
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    t = rng.uniform(-config.translation, config.translation, 2) * size
    d = rng.uniform(-config.perspective, config.perspective, (4, 2)) * size
    p = c + (q - c) @ (s * R).T + t + d
    H_1to0 = cv2.getPerspectiveTransform(q.astype(np.float32), p.astype(np.float32)).astype(np.float64)
    return np.linalg.inv(H_1to0) / np.linalg.inv(H_1to0)[2, 2]


def homography_pair(photo: np.ndarray, rng: np.random.Generator, size: int, config: HomographyConfig,
                    name: str = "") -> Pair:
    """One homography pair from a grayscale photo [h, w] float in [0, 1], named `name`.

    Image 0 is a square patch of the photo resized to `size`; image 1 is the photo seen through H @ A0 (A0:
    photo -> image 0), so it shows photo content beyond image 0 where the quad leaves it (black beyond the
    photo). The quad is redrawn (up to 20 times) until H keeps every corner of both images in front.
    """
    h, w = photo.shape
    side = rng.uniform(*config.patch) * min(h, w)
    x0, y0 = rng.uniform(0, w - side), rng.uniform(0, h - side)
    r = size / side
    A0 = np.array([[r, 0.0, -r * x0], [0.0, r, -r * y0], [0.0, 0.0, 1.0]])
    corners = np.array([[0, 0, 1], [size - 1, 0, 1], [size - 1, size - 1, 1], [0, size - 1, 1]], np.float64).T
    for _ in range(20):
        H = sample_homography(rng, size, config)
        if np.all((H @ corners)[2] > 0) and np.all((np.linalg.inv(H) @ corners)[2] > 0):
            break
    else:
        raise RuntimeError("could not draw a homography keeping the image corners in front; reduce perspective")
    image0 = warp_antialiased(photo, A0, size)
    image1 = warp_antialiased(photo, H @ A0, size)
    return Pair(image0=image0, image1=image1, **homography_to_planar(H, size), H_0to1=H, name=name)


# ---------------------------------------------------------------------- OnePose++'s query warps (SPEC 3)


def _similarity(angle_deg: float, tx: float, ty: float, s: float) -> np.ndarray:
    c, n = s * np.cos(np.radians(angle_deg)), s * np.sin(np.radians(angle_deg))
    return np.array([[c, -n, tx], [n, c, ty], [0.0, 0.0, 1.0]])


def homography_sap(h: int, w: int, angle_deg: float = 0.0, tx: float = 0.0, ty: float = 0.0, scale: float = 1.0,
                   k0: float = 1.0, k1: float = 0.0, v0: float = 0.0, v1: float = 0.0) -> np.ndarray:
    """A similarity-affinity-perspective homography [3, 3] of an h x w image, in pixels: the image centred and
    scaled by max(w, h) / 2 to about [-1, 1], then H_S (rotation `angle_deg`, shift (tx, ty), zoom `scale`)
    H_A (squeeze k0, skew k1) H_P (perspective v0, v1, the last row), and mapped back (OnePose++'s
    `sample_homo.py` parametrisation)."""
    half = max(w / 2, h / 2)
    to_unit = _similarity(0, 0, 0, 1 / half) @ _similarity(0, -w / 2, -h / 2, 1)
    from_unit = _similarity(0, w / 2, h / 2, 1) @ _similarity(0, 0, 0, half)
    affine = np.array([[k0, k1, 0.0], [0.0, 1 / k0, 0.0], [0.0, 0.0, 1.0]])
    persp = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [v0, v1, 1.0]])
    return from_unit @ _similarity(angle_deg, tx, ty, scale) @ affine @ persp @ to_unit


def sample_homography_sap(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """OnePose++'s random query warp (SPEC 3): angle U(-180, 180), shift U(-0.25, 0.25)^2, zoom U(0.25, 1),
    skew U(-0.1, 0.1), perspective U(-0.5, 0.5)^2 (no squeeze), drawn from `rng` in that order."""
    angle = rng.uniform(-180, 180)
    tx, ty = rng.uniform(-0.25, 0.25, 2)
    scale = rng.uniform(0.25, 1)
    k1 = rng.uniform(-0.1, 0.1)
    v0, v1 = rng.uniform(-0.5, 0.5, 2)
    return homography_sap(h, w, angle, tx, ty, scale, 1.0, k1, v0, v1)


def warp_query(image: np.ndarray, K: np.ndarray, H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A query view warped by H (pixels to pixels, OpenCV centres): the image (bilinear, black outside) and the
    intrinsics `H K` that project object points straight into the warped image (up to the homogeneous scale)."""
    h, w = image.shape[:2]
    out = cv2.warpPerspective(image, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out, H @ K
