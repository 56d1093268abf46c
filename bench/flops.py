"""Analytic FLOP counts of the networks and the CPU's peak estimate, for the speed benchmark (eval/bench.py).

Counts are 2 FLOPs per multiply-accumulate of the convolutions, linear layers and attention / similarity
products (SPEC 1.3, 1.6-1.8); element-wise work (norms, activations, softmax, bilinear upsampling) is left out,
so the count is a lower bound of the work and the honest denominator for "fraction of peak".
"""

from __future__ import annotations

import os
import platform

from onepose_jax.nets.configs import BackboneConfig, LoFTRConfig, MatcherConfig, TransformerConfig


def _conv(h: int, w: int, cin: int, cout: int, k: int) -> int:
    """FLOPs of a k x k conv producing an h x w map."""
    return 2 * h * w * cin * cout * k * k


def backbone_flops(cfg: BackboneConfig, h: int, w: int, batch: int = 1) -> int:
    """ResNet-FPN 8/2 (SPEC 1.3) on `batch` images of h x w (multiples of 8)."""
    d0, d1, d2 = cfg.block_dims
    h2, w2, h4, w4, h8, w8 = h // 2, w // 2, h // 4, w // 4, h // 8, w // 8
    f = _conv(h2, w2, 1, cfg.initial_dim, 7)
    f += 4 * _conv(h2, w2, d0, d0, 3)  # layer1: two blocks of two 3x3 convs, no downsample
    f += _conv(h4, w4, d0, d1, 3) + 3 * _conv(h4, w4, d1, d1, 3) + _conv(h4, w4, d0, d1, 1)  # layer2
    f += _conv(h8, w8, d1, d2, 3) + 3 * _conv(h8, w8, d2, d2, 3) + _conv(h8, w8, d1, d2, 1)  # layer3
    f += _conv(h8, w8, d2, d2, 1)  # layer3_outconv
    f += _conv(h4, w4, d1, d2, 1) + _conv(h4, w4, d2, d2, 3) + _conv(h4, w4, d2, d1, 3)  # layer2 FPN
    f += _conv(h2, w2, d0, d1, 1) + _conv(h2, w2, d1, d1, 3) + _conv(h2, w2, d1, d0, 3)  # layer1 FPN
    return batch * f


def encoder_layer_flops(n_query: int, n_source: int, d: int, nhead: int, attention: str = "linear") -> int:
    """One LoFTR encoder layer (SPEC 1.6): q/merge on the queries, k/v on the source, 2d->2d->d MLP, attention."""
    head = d // nhead
    proj = 2 * n_query * d * d + 2 * n_source * d * d + n_query * (2 * d * 2 * d + 2 * d * d)
    if attention == "linear":
        att = n_source * d * head + n_query * d + n_query * d * head  # KV, normaliser Z, messages
    else:
        att = 2 * n_query * n_source * d  # logits and weighted values
    return 2 * (proj + att)


def transformer_flops(cfg: TransformerConfig, n0: int, n1: int, groups: int = 1) -> int:
    """Both streams through every layer: self layers n0<-n0 and n1<-n1, cross layers n0<-n1 and n1<-n0."""
    per = 0
    for kind in cfg.layer_names:
        if kind == "self":
            per += encoder_layer_flops(n0, n0, cfg.d_model, cfg.nhead, cfg.attention)
            per += encoder_layer_flops(n1, n1, cfg.d_model, cfg.nhead, cfg.attention)
        else:
            per += encoder_layer_flops(n0, n1, cfg.d_model, cfg.nhead, cfg.attention)
            per += encoder_layer_flops(n1, n0, cfg.d_model, cfg.nhead, cfg.attention)
    return groups * per


def matcher_flops(cfg: MatcherConfig, h: int, w: int, n_points: int, n_fine: int) -> dict[str, int]:
    """OnePose++ matcher on one h x w query, n_points 3D points and n_fine fine windows, by stage."""
    lc = (h // 8) * (w // 8)
    enc, dims = 0, (3, *cfg.keypoints_encoder, cfg.coarse.d_model)
    for cin, cout in zip(dims[:-1], dims[1:], strict=True):
        enc += 2 * n_points * cin * cout
    ww = cfg.fine_window_size**2
    out = {
        "backbone": backbone_flops(cfg.backbone, h, w),
        "coarse_transformer": enc + transformer_flops(cfg.coarse, lc, n_points),
        "similarity": 2 * n_points * lc * cfg.coarse.d_model,
        "fine": transformer_flops(cfg.fine, ww, 1, groups=n_fine) + 2 * n_fine * ww * cfg.fine.d_model,
    }
    out["total"] = sum(out.values())
    return out


def loftr_flops(cfg: LoFTRConfig, h: int, w: int, n_fine: int) -> dict[str, int]:
    """LoFTR on an h x w pair (one backbone batch of 2) with n_fine fine windows per side, by stage."""
    lc = (h // 8) * (w // 8)
    cc, cf, ww = cfg.backbone.coarse_dim, cfg.backbone.fine_dim, cfg.fine_window_size**2
    fine = transformer_flops(cfg.fine, ww, ww, groups=n_fine) + 2 * n_fine * ww * cf
    if cfg.fine_concat_coarse_feat:
        fine += 2 * (2 * n_fine * cc * cf + 2 * n_fine * ww * 2 * cf * cf)  # down_proj, merge_feat, both sides
    out = {
        "backbone": backbone_flops(cfg.backbone, h, w, batch=2),
        "coarse_transformer": transformer_flops(cfg.coarse, lc, lc),
        "similarity": 2 * lc * lc * cc,
        "fine": fine,
    }
    out["total"] = sum(out.values())
    return out


def _cpuinfo() -> dict[str, str]:
    try:
        with open("/proc/cpuinfo") as f:
            block = f.read().split("\n\n")[0]
    except OSError:
        return {}
    pairs = (line.split(":", 1) for line in block.splitlines() if ":" in line)
    return {k.strip(): v.strip() for k, v in pairs}


def machine_info(fma_units: int = 2) -> dict:
    """CPU model, usable cores, ISA flags and a peak estimate cores * GHz * FLOP/cycle.

    FLOP/cycle per core = fma_units * lanes * 2 (an FMA is 2 FLOPs); lanes = 16 fp32 with AVX-512, 8 with
    AVX2. bf16 peak doubles it where avx512_bf16 (VDPBF16PS: 2 bf16 products per fp32 lane) or AMX exists.
    The clock is /proc/cpuinfo's nominal MHz (in a VM the host's boost clock is not visible), so this is an
    estimate, not a measured roofline.
    """
    info = _cpuinfo()
    flags = set(info.get("flags", "").split())
    cores = len(os.sched_getaffinity(0))
    ghz = float(info.get("cpu MHz", "0") or 0) / 1000.0
    lanes = 16 if "avx512f" in flags else 8 if "avx2" in flags else 4
    per_cycle = fma_units * lanes * 2
    bf16 = "avx512_bf16" in flags or "amx_bf16" in flags
    return {
        "model": info.get("model name", platform.processor()), "family": info.get("cpu family"),
        "model_id": info.get("model"), "cores": cores, "ghz_nominal": ghz,
        "isa": sorted(flags & {"avx2", "fma", "avx512f", "avx512_bf16", "avx512_vnni", "amx_bf16", "amx_tile"}),
        "fp32_flop_per_cycle_core": per_cycle,
        "peak_gflops_fp32": cores * ghz * per_cycle,
        "peak_gflops_bf16": cores * ghz * per_cycle * (2 if bf16 else 1),
    }
