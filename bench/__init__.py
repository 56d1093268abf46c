"""onepose_jax.bench: every comparison with the torch reference, side by side in one process (`onepose bench
nets|pose|sfm`, docs/benchmarks.md). The only package that imports torch and kornia.

`runner`: the settings, interleaved timing and the network cases' driver; `cases`: our networks and the
reference's on the same weights and inputs; `flops`: FLOP counts; `pose`: the matcher plus PnP per frame;
`sfm`: the SfM's stages; `reference_torch`: loading the reference's modules from a checkout.
"""

from onepose_jax.ops._exports import lazy_exports

__all__, __getattr__, __dir__ = lazy_exports(__name__, {
    "runner": ("BenchSettings", "markdown_table", "pin_threads", "require_torch", "run_benchmarks"),
    "pose": ("bench_pose",),
    "sfm": ("bench_sfm",),
})
