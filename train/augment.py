"""Photometric augmentation of grayscale training images; never geometric, so GT correspondences stay exact.

Every operation maps pixel (x, y) to pixel (x, y): global intensity changes (brightness, contrast, gamma),
additive Gaussian noise, and blurs with kernels symmetric about their centre (isotropic Gaussian, a centred
line kernel of odd length for motion blur), which move no content. JPEG re-encoding works on aligned 8x8
blocks and moves nothing either. Randomness comes only from the `np.random.Generator` passed in, so the
same generator state gives the same output (the trainer hands each example its own generator, see
`train.loop.DataSource`). The reference trains its 2D-3D matcher without photometric augmentation
(SPEC 3 `augmentor_method null`); this is for our LoFTR training on rendered data.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class AugmentConfig:
    """Ranges of the photometric changes; each image draws its own values.

    brightness: additive offset U(-b, b); contrast: factor U(lo, hi) about the image mean; gamma: exponent
    log-uniform in (lo, hi); noise_std: std U(lo, hi) of additive Gaussian noise; blur_prob / blur_sigma:
    chance and sigma U(lo, hi) (pixels) of an isotropic Gaussian blur; motion_prob / motion_length: chance
    and odd kernel length (pixels) of a centred linear motion blur at a random angle; jpeg_prob /
    jpeg_quality: chance and quality U(lo, hi) of a JPEG round trip. All probabilities in [0, 1].
    """

    brightness: float = 0.15
    contrast: tuple[float, float] = (0.7, 1.3)
    gamma: tuple[float, float] = (0.7, 1.4)
    noise_std: tuple[float, float] = (0.0, 0.03)
    blur_prob: float = 0.3
    blur_sigma: tuple[float, float] = (0.3, 1.2)
    motion_prob: float = 0.1
    motion_length: tuple[int, int] = (3, 7)
    jpeg_prob: float = 0.2
    jpeg_quality: tuple[int, int] = (40, 90)

    def __post_init__(self) -> None:
        for name in ("blur_prob", "motion_prob", "jpeg_prob"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"AugmentConfig.{name} must be a probability in [0, 1], got {p}")
        for name in ("contrast", "gamma", "noise_std", "blur_sigma", "motion_length", "jpeg_quality"):
            lo, hi = getattr(self, name)
            if lo > hi or lo < 0:
                raise ValueError(f"AugmentConfig.{name} must be a range (lo <= hi, lo >= 0), got {(lo, hi)}")
        if self.gamma[0] <= 0:
            raise ValueError(f"AugmentConfig.gamma must be positive, got {self.gamma}")
        if self.motion_length[0] < 1:
            raise ValueError(f"AugmentConfig.motion_length must be >= 1 pixel, got {self.motion_length}")
        if not 1 <= self.jpeg_quality[0] <= self.jpeg_quality[1] <= 100:
            raise ValueError(f"AugmentConfig.jpeg_quality must lie in [1, 100], got {self.jpeg_quality}")
        if self.brightness < 0:
            raise ValueError(f"AugmentConfig.brightness must be >= 0, got {self.brightness}")


DEFAULT = AugmentConfig()
#: identity: every range collapsed, every probability 0 (useful to switch augmentation off in one place)
NONE = AugmentConfig(brightness=0.0, contrast=(1.0, 1.0), gamma=(1.0, 1.0), noise_std=(0.0, 0.0),
                     blur_prob=0.0, motion_prob=0.0, jpeg_prob=0.0)


def motion_kernel(length: int, angle_deg: float) -> np.ndarray:
    """Centred line kernel [L, L] (L odd, sums to 1) along `angle_deg`; symmetric under a 180-degree turn,
    so its centre of mass is the centre pixel and it shifts no content."""
    if length < 1 or length % 2 == 0:
        raise ValueError(f"motion blur length must be a positive odd number of pixels, got {length}")
    k = np.zeros((length, length), np.float64)
    c = length // 2
    a = np.radians(angle_deg)
    for s in np.linspace(-c, c, 4 * length + 1):  # symmetric samples -> symmetric kernel
        x, y = c + s * np.cos(a), c + s * np.sin(a)
        k[int(round(y)), int(round(x))] += 1.0
    k = 0.5 * (k + k[::-1, ::-1])  # exact point symmetry despite round-half-to-even ties
    return (k / k.sum()).astype(np.float32)


def augment_image(image: np.ndarray, rng: np.random.Generator, config: AugmentConfig = DEFAULT) -> np.ndarray:
    """One photometrically augmented copy of a grayscale image.

    image: [H, W] float in [0, 1]; rng: the only source of randomness. Returns [H, W] float32 in [0, 1].
    The draws are made in a fixed order whatever the config, so changing one range changes only that effect.
    """
    img = np.asarray(image)
    if img.ndim != 2 or img.size == 0:
        raise ValueError(f"augment_image expects a grayscale image [H, W], got shape {img.shape}")
    if not np.issubdtype(img.dtype, np.floating):
        raise ValueError(f"augment_image expects float pixels in [0, 1], got dtype {img.dtype}")
    c = config
    u = rng.random(8)  # fixed number of uniform draws: op choices and parameters
    offset = c.brightness * (2 * u[0] - 1)
    contrast = c.contrast[0] + (c.contrast[1] - c.contrast[0]) * u[1]
    gamma = float(np.exp(np.log(c.gamma[0]) + (np.log(c.gamma[1]) - np.log(c.gamma[0])) * u[2]))
    noise = c.noise_std[0] + (c.noise_std[1] - c.noise_std[0]) * u[3]
    sigma = c.blur_sigma[0] + (c.blur_sigma[1] - c.blur_sigma[0]) * u[5]
    length = int(rng.integers(c.motion_length[0], c.motion_length[1] + 1)) | 1  # odd
    angle = float(rng.uniform(0.0, 180.0))
    quality = int(rng.integers(c.jpeg_quality[0], c.jpeg_quality[1] + 1))
    noise_field = rng.standard_normal(img.shape).astype(np.float32)
    blur, motion, jpeg = u[4] < c.blur_prob, u[6] < c.motion_prob, u[7] < c.jpeg_prob

    out = np.clip(img.astype(np.float32), 0.0, 1.0)
    if gamma != 1.0:
        out = out**gamma
    out = (out - out.mean()) * contrast + out.mean() + offset
    out = np.clip(out, 0.0, 1.0)
    if blur and sigma > 0:
        out = cv2.GaussianBlur(out, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT)
    if motion and length > 1:
        out = cv2.filter2D(out, -1, motion_kernel(length, angle), borderType=cv2.BORDER_REFLECT)
    if noise > 0:
        out = out + noise * noise_field
    out = np.clip(out, 0.0, 1.0)
    if jpeg:
        ok, enc = cv2.imencode(".jpg", np.rint(out * 255).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok:
            raise RuntimeError("cv2 could not JPEG-encode the image")
        out = cv2.imdecode(enc, cv2.IMREAD_GRAYSCALE).astype(np.float32) / 255.0
    return out.astype(np.float32)


def augment_pair(
    image0: np.ndarray, image1: np.ndarray, rng: np.random.Generator, config: AugmentConfig = DEFAULT
) -> tuple[np.ndarray, np.ndarray]:
    """Augment the two images of a pair independently (separate draws from `rng`, image 0 first).

    image0 / image1: [H, W] float in [0, 1]. Returns two [H, W] float32 images in [0, 1].
    """
    a0 = augment_image(image0, rng, config)
    a1 = augment_image(image1, rng, config)
    return a0, a1
