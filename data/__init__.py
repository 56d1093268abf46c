"""onepose_jax.data: capture formats (OnePose layout, ARKit, COLMAP, LINEMOD) with validation, the typed image
pair, views cut from rendered captures, homography pairs, and the headless renderer of the bundled objects."""

from onepose_jax.ops._exports import lazy_exports

__all__, __getattr__, __dir__ = lazy_exports(__name__, {
    "pair": ("BATCH_KEYS", "Pair", "PairError", "stack_pairs"),
    "validate": ("CaptureError",),
    "onepose": ("ObjectCapture", "Sequence", "read_box", "read_object", "read_sequence", "write_frame"),
    "views": ("RenderedViews",),
    "view_pairs": ("PairConfig", "ViewPairs"),
    "homography": ("HomographyConfig", "homography_pair"),
    "arkit": ("import_arkit",),
    "colmap_import": ("import_colmap",),
    "linemod": ("convert_linemod_sequence",),
    "synth": ("CaptureConfig", "load_bundled", "render_capture"),
})
