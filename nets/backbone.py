"""ResNet-FPN 8/2 backbone of LoFTR and OnePose++ (SPEC 1.3), NHWC.

Attribute names mirror the torch modules (`backbone.layer2_outconv2.3.weight` -> `layer2_outconv2[3].kernel`).
BatchNorm runs on running statistics by default (inference, as the reference's `model.eval()`); pass
`use_running_average=False` to a call, or use `model.train()`, for batch statistics.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx
from onepose_jax.nets.configs import BackboneConfig

# torch's kaiming_normal_(mode="fan_out", nonlinearity="relu") used by the reference's init (SPEC 1.3).
_KAIMING_FAN_OUT = nnx.initializers.variance_scaling(2.0, "fan_out", "normal")


def _conv(cin: int, cout: int, k: int, stride: int, rngs: nnx.Rngs) -> nnx.Conv:
    """Bias-free conv with torch's symmetric zero padding k//2."""
    p = k // 2
    return nnx.Conv(
        cin, cout, (k, k), strides=(stride, stride), padding=((p, p), (p, p)), use_bias=False,
        kernel_init=_KAIMING_FAN_OUT, rngs=rngs,
    )


def _bn(c: int, rngs: nnx.Rngs) -> nnx.BatchNorm:
    # torch momentum 0.1 == flax momentum 0.9; exact (two-pass) variance in training mode.
    return nnx.BatchNorm(
        c, use_running_average=True, momentum=0.9, epsilon=1e-5, use_fast_variance=False, rngs=rngs
    )


class LeakyReLU(nnx.Module):
    """Parameterless LeakyReLU(0.01), kept as a list entry so torch Sequential indices line up."""

    def __call__(self, x):
        return jax.nn.leaky_relu(x, 0.01)


def upsample2x_align_corners(x: jax.Array) -> jax.Array:
    """Bilinear 2x upsampling with align_corners=True (torch F.interpolate), NHWC.

    Args: x [B, h, w, C]. Returns [B, 2h, 2w, C]; output pixel i samples source i*(n-1)/(2n-1).
    Separable: lerp along rows, then along columns (the same two-tap products as torch's 2D kernel).
    """
    def lerp(a: jax.Array, axis: int) -> jax.Array:
        n = a.shape[axis]
        m = 2 * n
        if n == 1:
            return jnp.repeat(a, 2, axis=axis)
        # positions in at least float32 (float64 when the maps are: the float64 parity run), never bf16
        pos = jnp.promote_types(a.dtype, jnp.float32)
        src = jnp.arange(m, dtype=pos) * (jnp.asarray(n - 1, pos) / jnp.asarray(m - 1, pos))
        i0 = jnp.clip(jnp.floor(src).astype(jnp.int32), 0, n - 1)
        i1 = jnp.minimum(i0 + 1, n - 1)
        w1 = src - i0.astype(pos)
        shape = [1] * a.ndim
        shape[axis] = m
        w1 = w1.reshape(shape).astype(a.dtype)
        return jnp.take(a, i0, axis=axis) * (1 - w1) + jnp.take(a, i1, axis=axis) * w1

    return lerp(lerp(x, 1), 2)


class BasicBlock(nnx.Module):
    """relu(bn1(conv1 x)) -> bn2(conv2 .) ; out = relu(downsample(x) + y); downsample only when stride != 1."""

    def __init__(self, cin: int, cout: int, stride: int, *, rngs: nnx.Rngs):
        self.conv1 = _conv(cin, cout, 3, stride, rngs)
        self.conv2 = _conv(cout, cout, 3, 1, rngs)
        self.bn1 = _bn(cout, rngs)
        self.bn2 = _bn(cout, rngs)
        if stride != 1:
            self.downsample = nnx.List([_conv(cin, cout, 1, stride, rngs), _bn(cout, rngs)])
        else:
            self.downsample = None

    def __call__(self, x, use_running_average: bool | None = None):
        ura = use_running_average
        y = jax.nn.relu(self.bn1(self.conv1(x), use_running_average=ura))
        y = self.bn2(self.conv2(y), use_running_average=ura)
        if self.downsample is not None:
            x = self.downsample[1](self.downsample[0](x), use_running_average=ura)
        return jax.nn.relu(x + y)


class ResNetFPN(nnx.Module):
    """ResNet-FPN 8/2 (SPEC 1.3). Input [B, H, W, 1] with H, W multiples of 8.

    Returns (coarse [B, H/8, W/8, block_dims[2]], fine [B, H/2, W/2, block_dims[0]]).
    """

    def __init__(self, config: BackboneConfig, *, rngs: nnx.Rngs):
        self.config = config
        d0, d1, d2 = config.block_dims
        self.conv1 = _conv(1, config.initial_dim, 7, 2, rngs)
        self.bn1 = _bn(config.initial_dim, rngs)
        self.layer1 = nnx.List([BasicBlock(config.initial_dim, d0, 1, rngs=rngs), BasicBlock(d0, d0, 1, rngs=rngs)])
        self.layer2 = nnx.List([BasicBlock(d0, d1, 2, rngs=rngs), BasicBlock(d1, d1, 1, rngs=rngs)])
        self.layer3 = nnx.List([BasicBlock(d1, d2, 2, rngs=rngs), BasicBlock(d2, d2, 1, rngs=rngs)])
        self.layer3_outconv = _conv(d2, d2, 1, 1, rngs)
        self.layer2_outconv = _conv(d1, d2, 1, 1, rngs)
        self.layer2_outconv2 = nnx.List([_conv(d2, d2, 3, 1, rngs), _bn(d2, rngs), LeakyReLU(), _conv(d2, d1, 3, 1, rngs)])
        self.layer1_outconv = _conv(d0, d1, 1, 1, rngs)
        self.layer1_outconv2 = nnx.List([_conv(d1, d1, 3, 1, rngs), _bn(d1, rngs), LeakyReLU(), _conv(d1, d0, 3, 1, rngs)])

    def check_image(self, image: jax.Array, name: str = "image") -> None:
        """Raise ValueError unless `image` is [B, H, W, 1] with H, W positive multiples of 8."""
        if image.ndim != 4:
            raise ValueError(f"{name} must be [B, H, W, 1] (NHWC), got rank {image.ndim} shape {tuple(image.shape)}")
        if image.shape[-1] != 1:
            raise ValueError(f"{name} must have 1 channel (grayscale, NHWC), got shape {tuple(image.shape)}")
        h, w = image.shape[1:3]
        if h < 8 or w < 8 or h % 8 or w % 8:
            raise ValueError(f"{name} height and width must be positive multiples of 8, got {h}x{w}")

    def _outconv2(self, seq: nnx.List, x, ura):
        x = seq[1](seq[0](x), use_running_average=ura)
        return seq[3](seq[2](x))

    def internals(self, image: jax.Array, use_running_average: bool | None = None) -> dict[str, jax.Array]:
        """Every intermediate map (names as the torch submodule paths), for debugging and parity tests.

        Args: image [B, H, W, 1]. Returns a dict of NHWC maps, including 'coarse' and 'fine'.
        """
        self.check_image(image)
        ura = use_running_average
        out = {}
        out["conv1"] = x = self.conv1(image.astype(jnp.float32))
        out["bn1"] = x = self.bn1(x, use_running_average=ura)
        x = jax.nn.relu(x)
        for name in ("layer1", "layer2", "layer3"):
            for block in getattr(self, name):
                x = block(x, ura)
            out[name] = x
        x3_out = self.layer3_outconv(out["layer3"])
        out["layer2_outconv"] = y = self.layer2_outconv(out["layer2"])
        out["layer2_outconv2"] = x2_out = self._outconv2(self.layer2_outconv2, y + upsample2x_align_corners(x3_out), ura)
        out["layer1_outconv"] = y = self.layer1_outconv(out["layer1"])
        x1_out = self._outconv2(self.layer1_outconv2, y + upsample2x_align_corners(x2_out), ura)
        out["coarse"], out["fine"] = x3_out, x1_out
        return out

    def __call__(self, image: jax.Array, use_running_average: bool | None = None) -> tuple[jax.Array, jax.Array]:
        """Coarse (1/8) and fine (1/2) maps of `image` [B, H, W, 1] (see class docstring)."""
        out = self.internals(image, use_running_average)
        return out["coarse"], out["fine"]
