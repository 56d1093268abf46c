"""Pictures of an evaluation: 3D boxes on frames, match drawings, coloured PLY clouds, plots, sheets.

Images are numpy uint8 RGB [H, W, 3] (grayscale [H, W] inputs are expanded). Poses are
`T_cam_obj` 4x4 (object -> camera), K the 3x3 intrinsics of the image being drawn on. Files are
written atomically (temporary name, then rename). Matplotlib is used through its object API with
the Agg canvas, so nothing here touches pyplot's global state or the user's backend.
"""

from __future__ import annotations

import io
import os
from collections.abc import Callable, Mapping, Sequence

import cv2
import numpy as np
from jaxtyping import Bool, Float, Real
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from onepose_jax.eval import metrics as M
from onepose_jax.eval import report as R
from onepose_jax.ops import geometry as G
from onepose_jax.ops.files import write_ply  # noqa: F401 (the PLY writer of the pictures, one home: ops.files)

GT_COLOR = (0, 255, 0)  # green, as in the OnePose++ paper's figures
EST_COLOR = (0, 0, 255)  # blue

# Corner order of box3d_corners.txt (reference `parse_scanned_data.py:get_bbox3d`, extents e):
# 0 (-x,-y,-z) 1 (+x,-y,-z) 2 (+x,-y,+z) 3 (-x,-y,+z), then 4..7 the same with +y.
# So 0-1-2-3 and 4-5-6-7 are the two y-faces, and i -- i+4 join them.
BOX_EDGES = np.array(
    [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]]
)


def box_corners(extent: Sequence[float]) -> np.ndarray:
    """The 8 corners [8, 3] of an origin-centred box with side lengths `extent` (3,), in file order
    (`data.arkit.box_corners_from_extents`)."""
    from onepose_jax.data.arkit import box_corners_from_extents

    return box_corners_from_extents(extent)


def to_rgb(image: np.ndarray) -> np.ndarray:
    """Copy of `image` as uint8 RGB [H, W, 3] from [H, W], [H, W, 1] or [H, W, 3] uint8 input."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got {image.dtype}")
    if image.ndim == 2:
        return np.repeat(image[:, :, None], 3, axis=2)
    if image.ndim == 3 and image.shape[2] in (1, 3):
        return np.repeat(image, 3, axis=2) if image.shape[2] == 1 else image.copy()
    raise ValueError(f"image must be [H, W] or [H, W, 3], got shape {image.shape}")


def _clip_segment(p: np.ndarray, q: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """Liang-Barsky clip of segment p->q (2,) to the box [lo, hi]; returns (p, q) or None."""
    t0, t1, d = 0.0, 1.0, q - p
    for axis in range(2):
        for num, den in ((p[axis] - lo[axis], -d[axis]), (hi[axis] - p[axis], d[axis])):
            if den == 0:
                if num < 0:
                    return None
                continue
            t = num / den
            if den < 0:
                t0 = max(t0, t)
            else:
                t1 = min(t1, t)
    return None if t0 > t1 else (p + t0 * d, p + t1 * d)


def draw_box(
    image: np.ndarray,
    corners_obj: np.ndarray,
    T_cam_obj: np.ndarray,
    K: np.ndarray,
    color,
    thickness: int = 2,
) -> np.ndarray:
    """Draw the 12 projected edges of a 3D box (corners [8, 3], object frame) in place on RGB `image`.

    Edges with a corner at or behind the camera plane are skipped; the rest are clipped to a margin
    around the image so far-off corners cannot overflow OpenCV's integer coordinates.
    """
    corners_obj = np.asarray(corners_obj, np.float64)
    if corners_obj.shape != (8, 3):
        raise ValueError(f"box corners must be [8, 3], got shape {corners_obj.shape}")
    Rm, t = M.as_pose(T_cam_obj, "T_cam_obj")
    cam = corners_obj @ Rm.T + t
    uv = G.project(K, cam)[0]
    h, w = image.shape[:2]
    lo, hi = np.array([-w, -h], float), np.array([2 * w, 2 * h], float)
    for i, j in BOX_EDGES:
        if cam[i, 2] <= 0 or cam[j, 2] <= 0:
            continue
        seg = _clip_segment(uv[i], uv[j], lo, hi)
        if seg is not None:
            a, b = (tuple(int(round(v)) for v in s) for s in seg)
            cv2.line(image, a, b, tuple(int(c) for c in color), thickness, cv2.LINE_8)
    return image


def draw_pose_frame(
    image: np.ndarray,
    corners_obj: np.ndarray,
    K: np.ndarray,
    T_gt: np.ndarray | None,
    T_est: np.ndarray | None,
    thickness: int = 2,
) -> np.ndarray:
    """RGB copy of `image` with the ground-truth box in green and the estimated box in blue (if given)."""
    out = to_rgb(image)
    if T_gt is not None:
        draw_box(out, corners_obj, T_gt, K, GT_COLOR, thickness)
    if T_est is not None:
        draw_box(out, corners_obj, T_est, K, EST_COLOR, thickness)
    return out


def _colors(values: np.ndarray, cmap: str, vmin: float, vmax: float) -> np.ndarray:
    scaled = np.clip((np.asarray(values, np.float64) - vmin) / max(vmax - vmin, 1e-12), 0.0, 1.0)
    return (colormaps[cmap](scaled)[:, :3] * 255).round().astype(np.uint8)


def draw_matches_2d2d(
    image0: np.ndarray,
    image1: np.ndarray,
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    confidence: Float[np.ndarray, " M"] | Sequence[float] | None = None,
    correct: Bool[np.ndarray, " M"] | Sequence[bool] | None = None,
) -> np.ndarray:
    """Two images side by side (image1 to the right) with a line per match kpts0[i] <-> kpts1[i] ([M, 2] px).

    Colour by `correct` [M] bool (green right, red wrong) if given, else by `confidence` [M] in [0, 1]
    (jet colormap), else green. Returns RGB [max(H0, H1), W0 + W1, 3].
    """
    a, b = to_rgb(image0), to_rgb(image1)
    kpts0, kpts1 = np.asarray(kpts0, np.float64), np.asarray(kpts1, np.float64)
    if kpts0.ndim != 2 or kpts0.shape[1] != 2 or kpts0.shape != kpts1.shape:
        raise ValueError(f"kpts0/kpts1 must both be [M, 2], got {kpts0.shape} and {kpts1.shape}")
    n = len(kpts0)
    if correct is not None:
        correct = np.asarray(correct, bool).reshape(-1)
        if len(correct) != n:
            raise ValueError(f"correct has {len(correct)} entries for {n} matches")
        colors = np.where(correct[:, None], np.array([0, 255, 0], np.uint8), np.array([255, 0, 0], np.uint8))
    elif confidence is not None:
        confidence = np.asarray(confidence, np.float64).reshape(-1)
        if len(confidence) != n:
            raise ValueError(f"confidence has {len(confidence)} entries for {n} matches")
        colors = _colors(confidence, "jet", 0.0, 1.0)
    else:
        colors = np.tile(np.array([0, 255, 0], np.uint8), (n, 1))
    h = max(a.shape[0], b.shape[0])
    canvas = np.zeros((h, a.shape[1] + b.shape[1], 3), np.uint8)
    canvas[: a.shape[0], : a.shape[1]] = a
    canvas[: b.shape[0], a.shape[1] :] = b
    shift = np.array([a.shape[1], 0.0])
    for p, q, c in zip(kpts0, kpts1 + shift, colors, strict=True):
        p_i, q_i, col = (
            tuple(int(round(v)) for v in p),
            tuple(int(round(v)) for v in q),
            tuple(int(v) for v in c),
        )
        cv2.line(canvas, p_i, q_i, col, 1, cv2.LINE_AA)
        cv2.circle(canvas, p_i, 2, col, -1, cv2.LINE_AA)
        cv2.circle(canvas, q_i, 2, col, -1, cv2.LINE_AA)
    return canvas


def draw_matches_2d3d(
    image: np.ndarray,
    kpts_2d: np.ndarray,
    pts_3d: np.ndarray,
    T_cam_obj: np.ndarray,
    K: np.ndarray,
    max_error_px: float = 10.0,
) -> np.ndarray:
    """Query image with 2D-3D matches: keypoints [M, 2] coloured by reprojection error, projections of pts_3d [M, 3].

    Error colour runs green (0 px) to red (>= max_error_px) (RdYlGn reversed); each projected 3D point
    is a small white dot joined to its keypoint by a line of the same colour. Returns RGB [H, W, 3].
    """
    out = to_rgb(image)
    kpts_2d, pts_3d = np.asarray(kpts_2d, np.float64), np.asarray(pts_3d, np.float64)
    if kpts_2d.ndim != 2 or kpts_2d.shape[1] != 2 or pts_3d.shape != (len(kpts_2d), 3):
        raise ValueError(f"kpts_2d must be [M, 2] and pts_3d [M, 3], got {kpts_2d.shape} and {pts_3d.shape}")
    Rm, t = M.as_pose(T_cam_obj, "T_cam_obj")
    cam = pts_3d @ Rm.T + t
    front = cam[:, 2] > 0
    proj = G.project(K, np.where(front[:, None], cam, 1.0))[0]
    err = np.where(front, np.linalg.norm(proj - kpts_2d, axis=1), np.inf)
    colors = _colors(np.minimum(err, max_error_px), "RdYlGn_r", 0.0, max_error_px)
    for k, p, c, ok in zip(kpts_2d, proj, colors, front, strict=True):
        k_i, col = tuple(int(round(v)) for v in k), tuple(int(v) for v in c)
        if ok and np.all(np.abs(p) < 1e5):
            p_i = tuple(int(round(v)) for v in p)
            cv2.line(out, k_i, p_i, col, 1, cv2.LINE_AA)
            cv2.circle(out, p_i, 1, (255, 255, 255), -1)
        cv2.circle(out, k_i, 3, col, 1, cv2.LINE_AA)
    return out


def write_png(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write an RGB (or grayscale) uint8 image as PNG, atomically."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(to_rgb(image), cv2.COLOR_RGB2BGR))
    if not ok:
        raise OSError(f"PNG encoding failed for {path}")
    R.atomic_write_bytes(path, buf.tobytes())


def _save_figure(fig: Figure, path: str | os.PathLike, dpi: int) -> None:
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    R.atomic_write_bytes(path, buf.getvalue())


def plot_success_curves(
    path: str | os.PathLike,
    curves: Mapping[str, tuple[np.ndarray, np.ndarray]],
    xlabel: str,
    title: str = "",
    dpi: int = 100,
) -> None:
    """PNG plot of success rate (y, in [0, 1]) against threshold (x); curves: label -> (x [T], y [T])."""
    fig = Figure(figsize=(5, 3.5))
    ax = fig.add_subplot()
    for label, (x, y) in curves.items():
        ax.plot(np.asarray(x), 100 * np.asarray(y), label=label, marker=".")
    ax.set(xlabel=xlabel, ylabel="success rate (%)", ylim=(0, 100), title=title)
    ax.grid(alpha=0.3)
    if curves:
        ax.legend(loc="lower right")
    fig.tight_layout()
    _save_figure(fig, path, dpi)


def training_curves(records: Sequence[Mapping], window: int = 50) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Curves of a run's `metrics.jsonl` records (`train.logging`): 'loss' as the mean of the logged losses
    over the last `window` steps at each logged step, and each validation metric (`val/<name>` keys, as
    `train.logging` writes them, without the per-object `val/<name>/<object>` ones) at the steps it was
    measured. Returns name -> (steps [n], values [n])."""
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    train = sorted((int(r["step"]), float(r["loss"])) for r in records if r.get("loss") is not None)
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    if train:
        steps, loss = (np.asarray(v) for v in zip(*train, strict=True))
        mean = np.array([loss[(steps > s - window) & (steps <= s)].mean() for s in steps])
        out["loss"] = (steps, mean)
    keys = sorted({k for r in records for k in r if k.startswith("val/") and k.count("/") == 1})
    for key in keys:
        pts = sorted((int(r["step"]), float(r[key])) for r in records if r.get(key) is not None)
        out[key[4:]] = tuple(np.asarray(v) for v in zip(*pts, strict=True))
    return out


def plot_training_curves(path: str | os.PathLike, curves: Mapping[str, tuple[np.ndarray, np.ndarray]],
                         title: str = "", dpi: int = 100) -> None:
    """PNG of `training_curves`: the loss on the left axis, one panel per validation metric beside it."""
    names = [k for k in curves if k != "loss"]
    fig = Figure(figsize=(4 * (1 + len(names)), 3.2))
    axes = fig.subplots(1, 1 + len(names), squeeze=False)[0]
    if "loss" in curves:
        axes[0].plot(*curves["loss"], color="tab:blue")
    axes[0].set(xlabel="update", ylabel="training loss (running mean)", title=title)
    for ax, name in zip(axes[1:], names, strict=True):
        ax.plot(*curves[name], marker="o", color="tab:orange")
        ax.set(xlabel="update", ylabel=name)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    _save_figure(fig, path, dpi)


def cm_degree_curve(
    frames: Sequence[R.FrameResult], thresholds: Real[np.ndarray, " T"] | Sequence[float]
) -> Float[np.ndarray, " T"]:
    """k cm-k deg success rate at each k [T], mean over objects of the per-object rates (SPEC.md 4)."""
    per_obj: dict[str, list[float]] = {}
    for fr in frames:
        worst = np.inf if fr.failed else max(fr.errors["R_err_deg"], fr.errors["t_err_cm"])
        per_obj.setdefault(fr.object, []).append(worst)
    ks = np.asarray(thresholds, np.float64)
    # R < k and t < k  <=>  max(R, t) < k, so one number per frame gives the whole curve.
    return np.mean([(np.asarray(v)[:, None] < ks[None, :]).mean(0) for v in per_obj.values()], axis=0)


def write_sequence_sheet(
    path: str | os.PathLike,
    panels: Sequence[np.ndarray],
    labels: Sequence[str],
    title: str,
    ncols: int = 4,
    dpi: int = 80,
) -> None:
    """One PNG: a grid of RGB panels (e.g. frames from `draw_pose_frame`) with a label each and a title."""
    if len(panels) == 0 or len(panels) != len(labels):
        raise ValueError(
            f"need one label per panel and at least one panel, got {len(panels)} / {len(labels)}"
        )
    ncols = min(ncols, len(panels))
    nrows = -(-len(panels) // ncols)
    fig = Figure(figsize=(3 * ncols, 3 * nrows + 0.6))
    for i, (img, lab) in enumerate(zip(panels, labels, strict=True)):
        ax = fig.add_subplot(nrows, ncols, i + 1)
        ax.imshow(to_rgb(img))
        ax.set_title(lab, fontsize=8)
        ax.axis("off")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    _save_figure(fig, path, dpi)


def write_summary_sheets(
    out_dir: str | os.PathLike,
    frames: Sequence[R.FrameResult],
    load_image: Callable[[R.FrameResult], np.ndarray],
    intrinsics: Callable[[R.FrameResult], np.ndarray],
    corners: Callable[[str], np.ndarray],
    max_panels: int = 12,
    th: M.Thresholds = M.REFERENCE_THRESHOLDS,
) -> list[str]:
    """One PNG per (object, sequence): evenly spaced frames with GT (green) / estimated (blue) boxes.

    load_image(frame) -> image, intrinsics(frame) -> K (3, 3) of that image, corners(object) -> [8, 3].
    The title carries the sequence's success rates. Returns the written paths.
    """
    groups: dict[tuple[str, str], list[R.FrameResult]] = {}
    for fr in frames:
        groups.setdefault((fr.object, fr.sequence), []).append(fr)
    written = []
    for (obj, seq), frs in groups.items():
        s = R.summarize(frs, th)
        rates = "  ".join(f"{k} {100 * v:.1f}%" for k, v in s.mean_over_objects.items())
        pick = np.unique(np.linspace(0, len(frs) - 1, min(max_panels, len(frs))).round().astype(int))
        panels, labels = [], []
        for i in pick:
            fr = frs[i]
            panels.append(draw_pose_frame(load_image(fr), corners(obj), intrinsics(fr), fr.T_gt, fr.T_est))
            e = fr.errors
            labels.append(
                f"{fr.frame}: {fr.failure}"
                if fr.failed
                else f"{fr.frame}: {e['R_err_deg']:.1f}deg {e['t_err_cm']:.1f}cm"
            )
        n_fail = sum(fr.failed for fr in frs)
        title = f"{obj} / {seq}: {len(frs)} frames, {n_fail} failed\n{rates}"
        path = os.path.join(os.fspath(out_dir), f"{obj}__{seq}.png")
        write_sequence_sheet(path, panels, labels, title)
        written.append(path)
    return written
