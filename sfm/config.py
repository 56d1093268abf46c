"""The SfM's settings (`ReconstructConfig`, with the depth solve's `DepthSolveConfig`): plain frozen dataclasses
in a module that imports no JAX, so the command line reads them (its flags are their fields) without starting
JAX. `sfm.reconstruct` and `sfm.depth_solve` re-export them."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Literal

from onepose_jax.ops.side import check_side
from tyro.conf import Suppress as tyro_suppress
from tyro.conf import arg as tyro_arg

Solver = Literal["lm", "gauss-newton"]


@dataclass(frozen=True)
class DepthSolveConfig:
    """solver: 'lm' (Levenberg-Marquardt, the reference's SecondOrder) or 'gauss-newton'; max_steps: solver
    iterations (the reference's DeepLM runs at most 14 LM steps); rtol / atol: optimistix's step and
    function tolerances (relative / absolute); obs_buckets: padded observation counts per track (a track
    with more observations than the largest bucket keeps its first that many); track_bucket: tracks per
    call are padded to a multiple of this."""

    solver: Solver = "lm"
    max_steps: int = 15
    rtol: float = 1e-8
    atol: float = 1e-8
    obs_buckets: tuple[int, ...] = (4, 8, 16, 32, 64)
    track_bucket: int = 256

    def __post_init__(self) -> None:
        if self.solver not in ("lm", "gauss-newton"):
            raise ValueError(f"DepthSolveConfig.solver must be 'lm' or 'gauss-newton', got {self.solver!r}")
        if self.max_steps < 1 or self.track_bucket < 1 or not self.obs_buckets or min(self.obs_buckets) < 1:
            raise ValueError("DepthSolveConfig: max_steps, track_bucket and every obs bucket must be >= 1")
        if not (self.rtol > 0 and self.atol > 0):
            raise ValueError("DepthSolveConfig: rtol and atol must be > 0")


@dataclass(frozen=True)
class ReconstructConfig:
    """The SfM's settings (SPEC 2). `onepose reconstruct` and `onepose evaluate-sfm` take their flags from these
    fields (`--down-ratio`, `--no-refine`, ...). The model records the side its features were computed at
    (`ObjectModel.side`), and queries are matched at that side; its observations stay in `color/` pixels."""

    sequences: tuple[int, ...] = (0,)
    """indices of the object's sequences to use (natural order; default: the first, as the reference does)"""
    down_ratio: int = 5
    """keep every n-th image (the reference's 5)"""
    covis_num: int = 10
    """pairs per image (SPEC 2.1)"""
    min_rotation: float = 10.0
    """degrees of relative rotation a pair needs (SPEC 2.1)"""
    every_neighbour: bool = False
    """pair each image with its nearest valid views (short captures) instead of the reference's partition"""
    coarse_thr: float | None = None
    """LoFTR's coarse match threshold (None: the checkpoint's)"""
    verification: Literal["colmap", "known-poses"] = "colmap"
    """two-view verification: COLMAP's RANSAC (the reference's) or the epipolar test under the known poses"""
    refine: bool = True
    """run the fine matching and the depth solve (off: the coarse model only)"""
    depth: Annotated[DepthSolveConfig, tyro_suppress] = field(default_factory=DepthSolveConfig)
    """the depth-only LM solve of the refinement (library only: no flags)"""
    box_filter: bool = True
    """keep only the points inside the object's 3D box (SPEC 2.5)"""
    max_points: int = 15000
    """keep at most this many points (SPEC 2.5)"""
    merge_dist: float = 1e-3
    """merge points closer than this many metres (SPEC 2.5)"""
    side: Annotated[int | None, tyro_arg(aliases=("--image-size",))] = None
    """resize the square `color/` crops to this side before matching (None: as they are; `onepose reconstruct`
    takes the side its matcher was trained at)"""

    def __post_init__(self) -> None:
        if self.side is not None:
            check_side(self.side)
        if self.down_ratio < 1:
            raise ValueError(f"down_ratio must be >= 1, got {self.down_ratio}")
        if self.covis_num < 1:
            raise ValueError(f"covis_num must be >= 1, got {self.covis_num}")
        if not self.sequences:
            raise ValueError("sequences must name at least one sequence")
