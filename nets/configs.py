"""Frozen configs of the networks and their presets (SPEC 1.1, 2.0).

Reference sizes: `LOFTR_OUTDOOR` (official LoFTR outdoor, `temp_bug_fix=True`), `LOFTR_SFM` (OnePose++'s
SfM LoFTR: window 9, no coarse concat, buggy PE) and `MATCHER` (the OnePose++ 2D-3D matcher).

`*_TINY`: the same architectures with small widths, sized to train on a 2-core CPU at 256x256:
backbone 32 / (32, 64, 96) (about 1/4 of the reference channels, so the 1/2-resolution FPN convs that
dominate the cost shrink ~16x), coarse d_model 96 with 4 heads of 24, fine d_model 32 with 4 heads of 8,
4 coarse layers instead of 8 / 6. A 256x256 image gives a 32x32 coarse grid (1024 tokens) and a
128x128 fine map. About 1.08M / 1.09M parameters (vs 11.5M / 10.2M). Measured on the shared 2-core CPU
under load (load average ~13): one jitted forward+backward with batch-statistics BatchNorm takes 2.5 s for
a 256x256 LoFTR_SFM_TINY pair with 128 fine matches and 0.9 s for MATCHER_TINY (256x256 query, 1024 points,
128 fine matches); compile 60-70 s once.

All presets by name: `PRESETS` ("loftr_outdoor", "loftr_sfm", "loftr_sfm_tiny", "matcher", "matcher_tiny"),
looked up with `preset(name)`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

_LAYER_KINDS = ("self", "cross")
_ATTENTIONS = ("linear", "full")


@dataclass(frozen=True)
class BackboneConfig:
    """ResNet-FPN 8/2 widths (SPEC 1.3). `initial_dim` must equal `block_dims[0]` (layer1 has no downsample)."""

    initial_dim: int = 128
    block_dims: tuple[int, int, int] = (128, 196, 256)

    def __post_init__(self):
        if len(self.block_dims) != 3:
            raise ValueError(f"block_dims must have 3 entries, got {self.block_dims}")
        if self.initial_dim != self.block_dims[0]:
            raise ValueError(
                f"initial_dim ({self.initial_dim}) must equal block_dims[0] ({self.block_dims[0]}): "
                "layer1 has stride 1 and therefore no downsample branch to change the width"
            )

    @property
    def coarse_dim(self) -> int:
        """Channels of the 1/8 map."""
        return self.block_dims[2]

    @property
    def fine_dim(self) -> int:
        """Channels of the 1/2 map."""
        return self.block_dims[0]


@dataclass(frozen=True)
class TransformerConfig:
    """A stack of LoFTR encoder layers (SPEC 1.6). `layer_names` lists 'self' / 'cross' per layer."""

    d_model: int = 256
    nhead: int = 8
    layer_names: tuple[str, ...] = ("self", "cross") * 4
    attention: str = "linear"

    def __post_init__(self):
        if self.d_model % self.nhead:
            raise ValueError(f"d_model ({self.d_model}) must be divisible by nhead ({self.nhead})")
        bad = [n for n in self.layer_names if n not in _LAYER_KINDS]
        if bad:
            raise ValueError(f"layer_names may only hold {_LAYER_KINDS}, got {bad}")
        if self.attention not in _ATTENTIONS:
            raise ValueError(f"attention must be one of {_ATTENTIONS}, got {self.attention!r}")


@dataclass(frozen=True)
class CoarseMatchingConfig:
    """Dual-softmax coarse matching (SPEC 1.7, 2.0).

    `temperature` is the divisor of the similarity exactly as the reference uses it (LoFTR 0.1; the matcher's
    code divides by 0.08 + 1e-4, so its preset stores that sum). `max_matches` is the static number of match
    slots; None means min(L0, L1), which mutual nearest neighbours can never exceed (no truncation).
    `border_top_left_only` reproduces the matcher's mask_border quirk (SPEC 10.4).
    """

    thr: float = 0.2
    border_rm: int = 2
    temperature: float = 0.1
    max_matches: int | None = None
    border_top_left_only: bool = False


def _check_matcher_widths(cfg: LoFTRConfig | MatcherConfig) -> None:
    """The transformers' widths must match the backbone's outputs and the fine window must be odd."""
    if cfg.coarse.d_model != cfg.backbone.coarse_dim:
        raise ValueError(
            f"coarse.d_model ({cfg.coarse.d_model}) must equal backbone.block_dims[2] ({cfg.backbone.coarse_dim})"
        )
    if cfg.fine.d_model != cfg.backbone.fine_dim:
        raise ValueError(
            f"fine.d_model ({cfg.fine.d_model}) must equal backbone.block_dims[0] ({cfg.backbone.fine_dim})"
        )
    if cfg.fine_window_size % 2 != 1:
        raise ValueError(f"fine_window_size must be odd, got {cfg.fine_window_size}")


@dataclass(frozen=True)
class LoFTRConfig:
    """LoFTR 2D-2D matcher (SPEC 2.0)."""

    backbone: BackboneConfig = BackboneConfig()
    coarse: TransformerConfig = TransformerConfig(256, 8, ("self", "cross") * 4)
    temp_bug_fix: bool = True
    match_coarse: CoarseMatchingConfig = CoarseMatchingConfig()
    fine_window_size: int = 5
    fine_concat_coarse_feat: bool = True
    fine: TransformerConfig = TransformerConfig(128, 8, ("self", "cross"))

    def __post_init__(self):
        _check_matcher_widths(self)


@dataclass(frozen=True)
class MatcherConfig:
    """OnePose++ 2D-3D matcher (SPEC 1.1). `keypoints_encoder` are the hidden widths of the xyz MLP."""

    backbone: BackboneConfig = BackboneConfig()
    keypoints_encoder: tuple[int, ...] = (32, 64, 128)
    coarse: TransformerConfig = TransformerConfig(256, 8, ("self", "cross") * 3)
    temp_bug_fix: bool = False
    match_coarse: CoarseMatchingConfig = CoarseMatchingConfig(
        thr=0.1, border_rm=2, temperature=0.08 + 1e-4, border_top_left_only=True
    )
    fine_window_size: int = 5
    fine: TransformerConfig = TransformerConfig(128, 8, ("self", "cross"))

    def __post_init__(self):
        _check_matcher_widths(self)

    @property
    def descriptor_dim(self) -> int:
        """Width of the coarse 3D descriptors (= coarse d_model)."""
        return self.coarse.d_model


replace = dataclasses.replace

LOFTR_OUTDOOR = LoFTRConfig()
LOFTR_SFM = LoFTRConfig(temp_bug_fix=False, fine_window_size=9, fine_concat_coarse_feat=False)
MATCHER = MatcherConfig()

_TINY_BACKBONE = BackboneConfig(initial_dim=32, block_dims=(32, 64, 96))
LOFTR_SFM_TINY = LoFTRConfig(
    backbone=_TINY_BACKBONE,
    coarse=TransformerConfig(96, 4, ("self", "cross") * 2),
    temp_bug_fix=False,
    fine_window_size=9,
    fine_concat_coarse_feat=False,
    fine=TransformerConfig(32, 4, ("self", "cross")),
)
MATCHER_TINY = MatcherConfig(
    backbone=_TINY_BACKBONE,
    keypoints_encoder=(16, 32, 64),
    coarse=TransformerConfig(96, 4, ("self", "cross") * 2),
    fine=TransformerConfig(32, 4, ("self", "cross")),
)

#: Every network preset by name (the lower-case name of its constant): what `onepose train --preset`,
#: `onepose convert --preset` and `train.matcher_task.load_feature_loftr` accept. Look names up with `preset`.
PRESETS: dict[str, LoFTRConfig | MatcherConfig] = {
    "loftr_outdoor": LOFTR_OUTDOOR,
    "loftr_sfm": LOFTR_SFM,
    "loftr_sfm_tiny": LOFTR_SFM_TINY,
    "matcher": MATCHER,
    "matcher_tiny": MATCHER_TINY,
}
#: The keys of `PRESETS` as a type (the choices of the CLI's --preset options).
PresetName = Literal["loftr_outdoor", "loftr_sfm", "loftr_sfm_tiny", "matcher", "matcher_tiny"]


def preset(name: str, kind: type | None = None) -> LoFTRConfig | MatcherConfig:
    """The network config preset `name` (a key of `PRESETS`; the constant's upper-case name works too).

    `kind` (LoFTRConfig or MatcherConfig), when given, is the config class the caller needs. Raises ValueError
    naming the valid presets for an unknown name or a preset of another kind.
    """
    config = PRESETS.get(name.lower()) if isinstance(name, str) else None
    if config is None:
        raise ValueError(f"unknown network preset {name!r}; presets: {', '.join(PRESETS)}")
    if kind is not None and not isinstance(config, kind):
        names = ", ".join(n for n, c in PRESETS.items() if isinstance(c, kind))
        raise ValueError(f"preset {name} is a {type(config).__name__}, not a {kind.__name__} (presets: {names})")
    return config


def loftr_config_from_reference(cfg: dict, *, max_matches: int | None = None) -> LoFTRConfig:
    """LoFTRConfig from the reference's lower-cased LoFTR config dict (`cfg.LOFTR` of LoFTR / OnePose++ SfM)."""
    rf = cfg["resnetfpn"]
    c, f, mc = cfg["coarse"], cfg["fine"], cfg["match_coarse"]
    return LoFTRConfig(
        backbone=BackboneConfig(rf["initial_dim"], tuple(rf["block_dims"])),
        coarse=TransformerConfig(c["d_model"], c["nhead"], tuple(c["layer_names"]), c.get("attention", "linear")),
        temp_bug_fix=bool(c["temp_bug_fix"]),
        match_coarse=CoarseMatchingConfig(
            thr=float(mc["thr"]), border_rm=int(mc["border_rm"]),
            temperature=float(mc["dsmax_temperature"]), max_matches=max_matches,
        ),
        fine_window_size=int(cfg["fine_window_size"]),
        fine_concat_coarse_feat=bool(cfg["fine_concat_coarse_feat"]),
        fine=TransformerConfig(f["d_model"], f["nhead"], tuple(f["layer_names"]), f.get("attention", "linear")),
    )


def matcher_config_from_reference(cfg: dict, *, max_matches: int | None = None) -> MatcherConfig:
    """MatcherConfig from the reference's `model.OnePosePlus` yaml block (as a dict)."""
    rf = cfg["loftr_backbone"]["resnetfpn"]
    c, f, mc = cfg["loftr_coarse"], cfg["loftr_fine"], cfg["coarse_matching"]
    kenc = cfg["keypoints_encoding"]
    if kenc["descriptor_dim"] != c["d_model"]:
        raise ValueError(f"keypoints_encoding.descriptor_dim {kenc['descriptor_dim']} != loftr_coarse.d_model {c['d_model']}")
    return MatcherConfig(
        backbone=BackboneConfig(rf["initial_dim"], tuple(rf["block_dims"])),
        keypoints_encoder=tuple(kenc["keypoints_encoder"]),
        coarse=TransformerConfig(
            c["d_model"], c["nhead"], tuple(c["layer_names"]) * int(c.get("layer_iter_n", 1)), c.get("attention", "linear")
        ),
        match_coarse=CoarseMatchingConfig(
            thr=float(mc["thr"]), border_rm=int(mc["border_rm"]),
            # the reference divides by temperature + 1e-4 (SPEC 10.6)
            temperature=float(mc["dual_softmax"]["temperature"]) + 1e-4,
            max_matches=max_matches, border_top_left_only=True,
        ),
        fine_window_size=int(f["window_size"]),
        fine=TransformerConfig(
            f["d_model"], f["nhead"], tuple(f["layer_names"]) * int(f.get("layer_iter_n", 1)), f.get("attention", "linear")
        ),
    )
