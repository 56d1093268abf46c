"""onepose_jax.nets: Flax NNX networks (LoFTR, the OnePose++ 2D-3D matcher), their configs and presets, our
checkpoints, the shipped weights and the converter of the official torch checkpoints."""

from onepose_jax.ops._exports import lazy_exports

__all__, __getattr__, __dir__ = lazy_exports(__name__, {
    "configs": ("BackboneConfig", "LoFTRConfig", "MatcherConfig", "PRESETS", "TransformerConfig", "preset"),
    "loftr": ("LoFTR",),
    "matcher": ("OnePosePlusMatcher",),
    "checkpoint": ("CheckpointError", "load_model", "load_params", "save_model", "save_params"),
    "pretrained": ("load_loftr",),
    "convert": ("ConversionError", "convert_state_dict"),
    "torch_reader": ("TorchCheckpointError", "load_torch_checkpoint"),
    "points": ("pad_points", "point_bucket"),
})
