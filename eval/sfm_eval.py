"""Point-cloud quality of the keypoint-free SfM against the true mesh, beside a SIFT SfM with the same poses.

For each rendered object (a capture of `data/synth` holds its mesh as `model.ply`): our coarse and refined
clouds (`sfm.reconstruct`) and a keypoint baseline (SIFT features of the same reference images, ratio-test
matches on the same covisibility pairs, the same pycolmap triangulation with the known poses and the same
box filter, track-length filter and merge) are scored with `eval.metrics.point_cloud_metrics`: accuracy
(fraction of points within 1, 3, 5 mm of the mesh) and completeness (fraction of surface samples within those
distances of a point).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from onepose_jax.eval.sift import sift_sfm
from onepose_jax.ops.files import atomic_write_text, read_ply_points, write_ply
from onepose_jax.sfm.reconstruct import ReconstructConfig, reconstruct


def cloud_picture(path: Path, mesh, clouds: dict[str, np.ndarray], title: str = "", max_mm: float = 5.0) -> None:
    """One panel per cloud (same view of the object frame), each point coloured by its distance to the mesh
    (0 to `max_mm` mm, viridis; further points at the top colour); written atomically as PNG."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from onepose_jax.eval.metrics import point_mesh_distance
    from onepose_jax.eval.pictures import write_png

    fig = Figure(figsize=(4.2 * len(clouds), 4.4))
    FigureCanvasAgg(fig)
    lo, hi = mesh.bounds
    for k, (name, pts) in enumerate(clouds.items()):
        ax = fig.add_subplot(1, len(clouds), k + 1, projection="3d")
        if len(pts):
            d = point_mesh_distance(pts, mesh) * 1000.0
            sc = ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], c=np.minimum(d, max_mm), cmap="viridis", vmin=0,
                            vmax=max_mm, s=2, depthshade=False)
            acc = np.mean(d < 1), np.mean(d < 3), np.mean(d < 5)
            ax.set_title(f"{name}: {len(pts)} points\nwithin 1/3/5 mm: {acc[0]:.0%} / {acc[1]:.0%} / {acc[2]:.0%}",
                         fontsize=9)
        else:
            ax.set_title(f"{name}: no points", fontsize=9)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_zlim(lo[2], hi[2])
        ax.set_box_aspect(np.maximum(hi - lo, 1e-6))  # metric: equal scale on the three axes
        ax.view_init(elev=25, azim=-60)
        ax.set_axis_off()
    if len(clouds) and any(len(p) for p in clouds.values()):
        fig.colorbar(sc, ax=fig.axes, shrink=0.6, label="distance to the mesh (mm)")
    fig.suptitle(title, fontsize=10)
    canvas = fig.canvas
    canvas.draw()
    write_png(path, np.asarray(canvas.buffer_rgba())[..., :3])


def evaluate_objects(captures: list[Path], out: Path, loftr, config: ReconstructConfig, *, weights_id: str = "",
                     progress: bool = False) -> dict[str, Any]:
    """Reconstruct each capture (ours and SIFT) and score the coarse, refined and SIFT clouds against its mesh;
    writes `out/<object>/` (our model folder, `sift.ply`, `clouds.png`: the three clouds coloured by error) and
    `out/sfm_eval.json`; returns the results."""
    import trimesh
    from onepose_jax.eval.metrics import point_cloud_metrics

    results: dict[str, Any] = {"config": asdict(config), "weights": weights_id, "objects": {}}
    for cap in captures:
        cap = Path(cap)
        mesh = trimesh.load(str(cap / "model.ply"), force="mesh", process=False)
        t0 = time.perf_counter()
        _, report = reconstruct(cap, out / cap.name, loftr, config, weights_id=weights_id, progress=progress)
        t_ours = time.perf_counter() - t0
        t0 = time.perf_counter()
        sift = sift_sfm(cap, out / cap.name / "sift_colmap", config)
        t_sift = time.perf_counter() - t0
        clouds = {"coarse": read_ply_points(out / cap.name / "model_coarse.ply"),
                  "refined": read_ply_points(out / cap.name / "model_refined.ply"), "sift": sift["points"]}
        write_ply(out / cap.name / "sift.ply", sift["points"])
        cloud_picture(out / cap.name / "clouds.png", mesh, clouds, title=cap.name)
        render = json.loads((cap / "render.json").read_text()) if (cap / "render.json").is_file() else {}
        results["objects"][cap.name] = {
            "texture": ("unknown" if "textured" not in render else "textured" if render["textured"] else "low-texture"),
            "seconds": {"ours": t_ours, "sift": t_sift},
            "ours_report": {k: report[k] for k in ("frames", "points", "stages")},
            "sift_report": {k: v for k, v in sift.items() if k not in ("points", "descriptors")},
            **{name: point_cloud_metrics(p, mesh) for name, p in clouds.items()},
        }
        atomic_write_text(out / "sfm_eval.json", json.dumps(results, indent=1, default=float) + "\n")
    return results


def table(results: dict[str, Any]) -> str:
    """One row per object and cloud: points, median distance, accuracy and completeness at 1 / 3 / 5 mm."""
    head = (f"{'object':32s} {'cloud':8s} {'points':>6s} {'median':>7s} {'acc@1':>6s} {'acc@3':>6s} {'acc@5':>6s} "
            f"{'comp@1':>6s} {'comp@3':>6s} {'comp@5':>6s}")
    rows = [head]
    for name, r in results["objects"].items():
        for cloud in ("coarse", "refined", "sift"):
            m = r[cloud]
            rows.append(f"{name:32s} {cloud:8s} {int(m['num_points']):6d} {m['median_dist_mm']:6.2f}m "
                        + " ".join(f"{m[f'acc@{k}mm']:6.3f}" for k in (1, 3, 5)) + " "
                        + " ".join(f"{m[f'comp@{k}mm']:6.3f}" for k in (1, 3, 5)))
    return "\n".join(rows)

