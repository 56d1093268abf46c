"""LoFTR encoder layer and the two-stream transformer (SPEC 1.6).

One stack serves both streams with shared weights. Two update orders:
- sequential (LoFTR, official and SfM): in a cross layer `feat1` attends to the UPDATED `feat0`;
- simultaneous (OnePose++ matcher): both streams read the other's previous value.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx
from onepose_jax.nets.configs import TransformerConfig
from onepose_jax.ops.attention import full_attention, linear_attention

# The reference initialises every parameter with dim > 1 by xavier_uniform (SPEC 1.6).
_XAVIER = nnx.initializers.xavier_uniform()


def _linear(cin: int, cout: int, rngs: nnx.Rngs) -> nnx.Linear:
    return nnx.Linear(cin, cout, use_bias=False, kernel_init=_XAVIER, rngs=rngs)


class ReLU(nnx.Module):
    """Parameterless ReLU, a list entry so torch Sequential indices line up."""

    def __call__(self, x):
        return jax.nn.relu(x)


class LoFTREncoderLayer(nnx.Module):
    """x + LN2(MLP([x, LN1(merge(attention(q(x), k(src), v(src))))])); no biases, dropout 0 (SPEC 1.6)."""

    def __init__(self, d_model: int, nhead: int, attention: str = "linear", *, rngs: nnx.Rngs):
        self.d_model, self.nhead, self.attention = d_model, nhead, attention
        self.q_proj = _linear(d_model, d_model, rngs)
        self.k_proj = _linear(d_model, d_model, rngs)
        self.v_proj = _linear(d_model, d_model, rngs)
        self.merge = _linear(d_model, d_model, rngs)
        self.mlp = nnx.List([_linear(2 * d_model, 2 * d_model, rngs), ReLU(), _linear(2 * d_model, d_model, rngs)])
        self.norm1 = nnx.LayerNorm(d_model, epsilon=1e-5, rngs=rngs)
        self.norm2 = nnx.LayerNorm(d_model, epsilon=1e-5, rngs=rngs)

    def __call__(self, x, source, x_mask=None, source_mask=None):
        """x [*B, L, d], source [*B, S, d], masks bool [*B, L] / [*B, S] (True = real). Returns [*B, L, d]."""
        heads = (self.nhead, self.d_model // self.nhead)
        q = self.q_proj(x).reshape(*x.shape[:-1], *heads)
        k = self.k_proj(source).reshape(*source.shape[:-1], *heads)
        v = self.v_proj(source).reshape(*source.shape[:-1], *heads)
        if self.attention == "linear":
            msg = linear_attention(q, k, v, q_mask=x_mask, kv_mask=source_mask)
        else:
            msg = full_attention(q, k, v, q_mask=x_mask, kv_mask=source_mask)
        msg = self.norm1(self.merge(msg.reshape(*x.shape[:-1], self.d_model)))
        msg = self.mlp[2](self.mlp[1](self.mlp[0](jnp.concatenate([x, msg], axis=-1))))
        return x + self.norm2(msg)


class LayerOutputs(NamedTuple):
    """Per-layer outputs of both streams: lists (one entry per layer) of feat0 [*B, L, d] / feat1 [*B, S, d]."""

    feat0: list
    feat1: list


class LocalFeatureTransformer(nnx.Module):
    """Self/cross layer stack over two token streams with shared weights (attribute `layers`, SPEC 1.6)."""

    def __init__(self, config: TransformerConfig, *, simultaneous: bool, rngs: nnx.Rngs):
        self.config = config
        self.simultaneous = simultaneous
        self.layers = nnx.List(
            [LoFTREncoderLayer(config.d_model, config.nhead, config.attention, rngs=rngs) for _ in config.layer_names]
        )

    @property
    def num_leading_self(self) -> int:
        """How many layers at the start are self layers. Their outputs depend on one stream only, so a caller
        that matches one image against many computes them once per image (`self_layers`, then `start=`)."""
        n = 0
        for kind in self.config.layer_names:
            if kind != "self":
                break
            n += 1
        return n

    def self_layers(self, feat, mask=None):
        """The leading self layers (`num_leading_self`) on one stream feat [*B, L, d], mask [*B, L]: what
        `per_layer` computes for either stream before its first cross layer."""
        if feat.shape[-1] != self.config.d_model:
            raise ValueError(f"transformer inputs must have {self.config.d_model} channels, got {feat.shape}")
        for layer in list(self.layers)[:self.num_leading_self]:
            feat = layer(feat, feat, mask, mask)
        return feat

    def per_layer(self, feat0, feat1, mask0=None, mask1=None, start: int = 0) -> LayerOutputs:
        """Run the layers from `start` on; returns the outputs of both streams after each of them.

        Args: feat0 [*B, L, d], feat1 [*B, S, d], mask0 [*B, L], mask1 [*B, S] bool (True = real token);
        start: the first layer to run (the streams are the outputs of the layers before it, e.g. of
        `self_layers` with start = `num_leading_self`).
        """
        d = self.config.d_model
        if feat0.shape[-1] != d or feat1.shape[-1] != d:
            raise ValueError(f"transformer inputs must have {d} channels, got {feat0.shape} and {feat1.shape}")
        if feat0.shape[:-2] != feat1.shape[:-2]:
            raise ValueError(f"batch shapes of the two streams differ: {feat0.shape} vs {feat1.shape}")
        if not 0 <= start <= len(self.layers):
            raise ValueError(f"start must be in [0, {len(self.layers)}], got {start}")
        out0, out1 = [], []
        for layer, kind in list(zip(self.layers, self.config.layer_names, strict=True))[start:]:
            if kind == "self":
                feat0, feat1 = layer(feat0, feat0, mask0, mask0), layer(feat1, feat1, mask1, mask1)
            elif self.simultaneous:
                feat0, feat1 = layer(feat0, feat1, mask0, mask1), layer(feat1, feat0, mask1, mask0)
            else:
                feat0 = layer(feat0, feat1, mask0, mask1)
                feat1 = layer(feat1, feat0, mask1, mask0)
            out0.append(feat0)
            out1.append(feat1)
        return LayerOutputs(out0, out1)

    def __call__(self, feat0, feat1, mask0=None, mask1=None, start: int = 0):
        """Final (feat0 [*B, L, d], feat1 [*B, S, d]); see `per_layer` for the arguments."""
        outs = self.per_layer(feat0, feat1, mask0, mask1, start)
        if not outs.feat0:
            return feat0, feat1
        return outs.feat0[-1], outs.feat1[-1]
