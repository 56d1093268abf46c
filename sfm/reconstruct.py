"""The keypoint-free SfM pipeline (SPEC 2): a reference capture in the OnePose layout -> an object model.

Stages, each writing its output atomically under `<out>/stages/` and skipped when a valid output for the same
inputs and settings is already there (so a killed run resumes where it stopped; `force` redoes them):

1. `pairs`: covisibility pairs from the known poses (`sfm.pairs.covis_from_pose`) over every `down_ratio`-th
   image of the chosen sequences;
2. `coarse`: LoFTR coarse-only matching of every pair (one jitted program, fixed-size outputs);
3. `keypoints`: repeatable grid keypoints per image (`sfm.keypoints.group_keypoints`);
4. `triangulate`: pycolmap with the poses fixed (`sfm.triangulate`), the coarse COLMAP model in
   `<out>/colmap/coarse`;
5. `fine`: greedy reference nodes and multi-view fine matching (`sfm.refine`);
6. `depth`: the depth-only Levenberg-Marquardt solve (`sfm.depth_solve`);
7. the model: box filter, track-length filter, 1 mm merge, features averaged over every observation, written
   as the folder `<out>/object_model/` (`sfm.object_model`) with `model_refined.ply`, `model_coarse.ply` and `report.json`.

It reads only what the OnePose layout holds for a reference sequence: `color/`, `intrin_ba/`, `poses_ba/` and
the object's `box3d_corners.txt`.
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from onepose_jax.ops.files import atomic_write_bytes, atomic_write_text, write_ply
from onepose_jax.sfm.config import ReconstructConfig


class ReconstructionError(ValueError):
    """A capture the SfM cannot reconstruct (too few frames, no matches, no points): names the capture and why."""


# ------------------------------------------------------------------------------------------------ input


@dataclass(frozen=True)
class Capture:
    """The reference images of one object: names ('<sequence>/color/<file>', relative to the object), grayscale
    crops [N, S, S] in [0, 1], K [N, 3, 3] (of the images as held here), T_cam_obj [N, 4, 4], sequence index [N],
    box corners [8, 3]; scale: the images' side over their `color/` files' (a resize maps x to
    scale * x + (scale - 1) / 2)."""

    path: Path
    names: tuple[str, ...]
    images: np.ndarray
    K: np.ndarray
    T_cam_obj: np.ndarray
    sequence: np.ndarray
    box: np.ndarray
    scale: float = 1.0


def read_capture(obj_dir: str | Path, config: ReconstructConfig) -> Capture:
    import cv2
    from onepose_jax.data.crop import resize_square
    from onepose_jax.data.onepose import CaptureError, read_object, read_sequence

    obj = read_object(obj_dir)
    names, images, Ks, Ts, seqs = [], [], [], [], []
    raw = None  # the side of the files
    for s in config.sequences:
        if not 0 <= s < len(obj.sequence_dirs):
            raise ReconstructionError(f"{obj.path}: no sequence {s} (it has {len(obj.sequence_dirs)})")
        seq = read_sequence(obj.sequence_dirs[s], decode_images=True)
        for k in range(0, len(seq.names), config.down_ratio):
            img = cv2.imread(str(seq.image_paths[k]), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise CaptureError(f"{seq.image_paths[k]}: image cannot be decoded")
            raw = raw or img.shape
            if img.shape != raw:
                raise CaptureError(f"{seq.image_paths[k]}: {img.shape[1]}x{img.shape[0]}, but the first image is "
                                   f"{raw[1]}x{raw[0]} (crops must share one size)")
            if img.shape[0] % 8 or img.shape[1] % 8:
                raise CaptureError(f"{seq.image_paths[k]}: image sides must be multiples of 8, got {img.shape}")
            K = seq.K_crop[k]
            if config.side is not None and config.side != img.shape[0]:
                if img.shape[0] != img.shape[1]:
                    raise CaptureError(f"{seq.image_paths[k]}: a side to resize to needs square crops, got "
                                       f"{img.shape}")
                img, A = resize_square(img, config.side)
                K = A @ K  # pixel centres
            names.append(seq.image_paths[k].relative_to(obj.path).as_posix())  # <sequence>/color/<file>
            images.append(img)
            Ks.append(K)
            Ts.append(seq.T_cam_obj[k])
            seqs.append(s)
    if len(names) < 2:
        raise ReconstructionError(f"{obj.path}: {len(names)} usable reference frame(s) after keeping every "
                                  f"{config.down_ratio}-th; the SfM needs at least 2 (lower --down-ratio)")
    return Capture(obj.path, tuple(names), np.stack(images).astype(np.float32) / 255.0, np.stack(Ks),
                   np.stack(Ts), np.asarray(seqs, np.int64), obj.box_corners, images[0].shape[0] / raw[0])


# ------------------------------------------------------------------------------------------------ stages


def _digest(*parts: Any) -> str:
    h = hashlib.sha256()
    for p in parts:
        if isinstance(p, np.ndarray):
            h.update(str(p.dtype).encode() + str(p.shape).encode() + np.ascontiguousarray(p).tobytes())
        else:
            h.update(json.dumps(p, sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]


class Stages:
    """Stage outputs as `<dir>/<name>.npz`, each tagged with the digest of its inputs and settings."""

    def __init__(self, directory: Path, force: bool, report: dict, progress: bool) -> None:
        self.dir, self.force, self.report, self.progress = directory, force, report, progress
        self.dir.mkdir(parents=True, exist_ok=True)

    def run(self, name: str, key: str, compute: Callable[[], dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
        path = self.dir / f"{name}.npz"
        if not self.force and path.is_file():
            try:
                with np.load(path, allow_pickle=False) as z:
                    if str(z["_key"]) == key:
                        self.report["stages"][name] = {"skipped": True, "seconds": 0.0}
                        return {k: z[k] for k in z.files if k != "_key"}
            except (OSError, ValueError, KeyError):
                pass  # damaged or from another version: redo it
        t0 = time.perf_counter()
        out = compute()
        buf = io.BytesIO()
        np.savez(buf, _key=np.asarray(key), **out)
        atomic_write_bytes(path, buf.getvalue())
        self.report["stages"].setdefault(name, {}).update(skipped=False, seconds=time.perf_counter() - t0)
        return out


def _ragged(arrays: list[np.ndarray], dtype, width: int) -> tuple[np.ndarray, np.ndarray]:
    offsets = np.concatenate([[0], np.cumsum([len(a) for a in arrays])]).astype(np.int64)
    flat = np.concatenate([np.asarray(a, dtype).reshape(-1, width) for a in arrays]) if arrays else \
        np.zeros((0, width), dtype)
    return flat, offsets


def split_ragged(flat: np.ndarray, offsets: np.ndarray) -> list[np.ndarray]:
    """The rows of a stage's flat array as one array per item (`offsets` [n + 1])."""
    return [flat[offsets[i]:offsets[i + 1]] for i in range(len(offsets) - 1)]


def _bar(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, disable=not enabled, leave=False)


def _coarse_tokens(model, coarse):
    return model.coarse_tokens(coarse)


def _coarse_match(model, t0, t1, thr, shapes):
    # without the [B, L0, L1] confidence matrix (ops.matching.dual_softmax_matches); reads the maps' shapes
    m = model.coarse_matches_from_tokens(t0, t1, shapes, thr=thr)
    return m.mkpts0_c, m.mkpts1_c, m.mconf, m.valid


def coarse_match_pairs(loftr, maps: tuple[np.ndarray, np.ndarray], pairs: np.ndarray, thr: float | None,
                       progress: bool = False, batch: int = 4) -> list[np.ndarray]:
    """Coarse-only LoFTR matches [M, 5] (x0, y0, x1, y1, conf: grid points 8 (i % w, i // w), as the
    reference's coarse mode) of every pair.

    maps: every image's backbone maps (`sfm.features.backbone_maps`). What depends on one image only is computed
    once per image and reused for all of its pairs, where the reference recomputes it per pair: the backbone,
    and `LoFTR.coarse_tokens` (position encoding and the transformer's leading self layer). Pairs then go
    through the remaining layers and the matching `batch` at a time in one jitted program (fixed-size outputs,
    the last batch padded).
    """
    import jax
    import jax.numpy as jnp
    from onepose_jax.nets.jitted import bind
    from onepose_jax.nets.loftr import BackboneFeatures

    coarse_all, fine_all = maps
    # match_coarse reads only the maps' shapes (grid and image size): pass shapes, not the maps
    shapes = BackboneFeatures(*(jax.ShapeDtypeStruct((batch,) + m.shape[1:], m.dtype)
                                for m in (coarse_all, coarse_all, fine_all, fine_all)))

    loftr.eval()
    tokens, match = bind(_coarse_tokens, loftr), bind(_coarse_match, loftr, ("shapes",))
    thr_ = jnp.float32(loftr.config.match_coarse.thr if thr is None else thr)
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    if not len(pairs):
        return []
    # the paired images' tokens, `batch` images per call (an image's tokens do not depend on the images beside
    # it); row pos[i] of tok is image i's
    used = np.unique(pairs)
    pos = np.zeros(len(coarse_all), np.int64)
    pos[used] = np.arange(len(used))
    ids = used[np.minimum(np.arange(-(-len(used) // batch) * batch), len(used) - 1)]
    tok = jnp.concatenate([tokens(jnp.asarray(coarse_all[ids[s:s + batch]])) for s in range(0, len(ids), batch)])

    def launch(start):  # returns at once (asynchronous dispatch): the next batch is queued while one is read
        chunk = pairs[start:start + batch]
        padded = np.concatenate([chunk, np.repeat(chunk[-1:], batch - len(chunk), 0)])
        return len(chunk), match(tok[pos[padded[:, 0]]], tok[pos[padded[:, 1]]], thr_, shapes=shapes)

    out = []
    with _bar(len(pairs), "coarse matching", progress) as bar:
        queued = launch(0)
        for start in range(0, len(pairs), batch):
            n, result = queued
            if start + batch < len(pairs):
                queued = launch(start + batch)
            k0, k1, conf, valid = (np.asarray(a) for a in result)
            for b in range(n):
                v = valid[b]
                out.append(np.c_[k0[b][v], k1[b][v], conf[b][v]].astype(np.float64))
            bar.update(n)
    return out


def _postprocess(points, obs_point, obs_image, box, config: ReconstructConfig, report: dict, tag: str):
    """Box filter, track-length filter, merge: (points [P', 3], obs_point, obs_image, kept_rows)."""
    from onepose_jax.sfm.filters import inside_box
    from onepose_jax.sfm.postprocess import merge_close, track_length_threshold

    n0 = len(points)
    in_box = inside_box(points, box)
    keep = in_box.copy() if config.box_filter else np.ones(n0, bool)
    lengths = np.bincount(obs_point, minlength=n0)
    L = track_length_threshold(lengths[keep], config.max_points)
    keep &= lengths >= L
    idx = np.nonzero(keep)[0]
    groups = merge_close(points[idx], config.merge_dist)
    new_of_old = np.full(n0, -1, np.int64)
    merged = np.zeros((len(groups), 3))
    for g, members in enumerate(groups):
        new_of_old[idx[members]] = g
        merged[g] = points[idx[members]].mean(0)
    rows = np.nonzero(new_of_old[obs_point] >= 0)[0]
    report[f"{tag}_points"] = {"triangulated": int(n0), "in_box": int(in_box.sum()),
                               "min_track_length": int(L), "merged": int(len(groups))}
    return merged, new_of_old[obs_point[rows]], obs_image[rows], rows


def reconstruct(obj_dir: str | Path, out: str | Path, loftr, config: ReconstructConfig = ReconstructConfig(), *,
                weights_id: str = "", force: bool = False, progress: bool = True):
    """Reconstruct the object of `obj_dir` into `out`; returns (ObjectModel, report dict). See the module
    docstring for the stages and files."""
    from onepose_jax.data.crop import unresize_pixels
    from onepose_jax.ops.files import encode_config
    from onepose_jax.sfm.features import average_features, backbone_maps
    from onepose_jax.sfm.keypoints import group_keypoints
    from onepose_jax.sfm.object_model import ObjectModel, capture_fingerprint
    from onepose_jax.sfm.pairs import covis_from_pose
    from onepose_jax.sfm.refine import (
        fine_match_tracks,
        greedy_reference_nodes,
        refine_depths,
        reproject_observations,
    )
    from onepose_jax.sfm.triangulate import triangulate

    out = Path(out)
    t_all = time.perf_counter()
    cap = read_capture(obj_dir, config)
    report: dict[str, Any] = {"capture": str(cap.path), "frames": len(cap.names), "weights": weights_id,
                              "config": asdict(config), "stages": {}}
    stages = Stages(out / "stages", force, report, progress)
    maps = functools.cache(lambda: backbone_maps(loftr, cap.images, chunk=8))  # once, only if a stage needs them
    cfg_key = _digest(asdict(config))
    in_key = _digest(cap.images, cap.K, cap.T_cam_obj, cap.sequence, weights_id)

    pairs = stages.run("pairs", _digest(in_key, cfg_key, "pairs"), lambda: {"pairs": covis_from_pose(
        cap.T_cam_obj, cap.sequence, config.covis_num, config.min_rotation, every_neighbour=config.every_neighbour)})[
        "pairs"]
    report["stages"]["pairs"]["count"] = int(len(pairs))
    if len(pairs) == 0:
        raise ReconstructionError(f"{cap.path}: no image pairs more than {config.min_rotation} degrees apart among "
                                  f"{len(cap.names)} frames")

    def coarse():
        m = coarse_match_pairs(loftr, maps(), pairs, config.coarse_thr, progress)
        flat, off = _ragged(m, np.float64, 5)
        return {"matches": flat, "offsets": off}

    cm = stages.run("coarse", _digest(in_key, cfg_key, "coarse"), coarse)
    matches = split_ragged(cm["matches"], cm["offsets"])
    report["stages"]["coarse"]["matches"] = int(len(cm["matches"]))
    if len(cm["matches"]) == 0:
        raise ReconstructionError(f"{cap.path}: LoFTR found no coarse matches in {len(pairs)} pairs")

    def keypoints():
        kps, scores, idx = group_keypoints(len(cap.names), pairs, matches)
        k, ko = _ragged(kps, np.int64, 2)
        s, _ = _ragged([x[:, None] for x in scores], np.float64, 1)
        m, mo = _ragged(idx, np.int64, 2)
        return {"keypoints": k, "kp_offsets": ko, "scores": s[:, 0], "index_matches": m, "match_offsets": mo}

    kp = stages.run("keypoints", _digest(in_key, cfg_key, "keypoints"), keypoints)
    kps = split_ragged(kp["keypoints"], kp["kp_offsets"])
    report["stages"]["keypoints"]["count"] = int(len(kp["keypoints"]))
    size_wh = (cap.images.shape[2], cap.images.shape[1])

    def tri():
        t = triangulate(out / "colmap" / "coarse_work", list(cap.names), cap.K, cap.T_cam_obj, size_wh, kps, pairs,
                        split_ragged(kp["index_matches"], kp["match_offsets"]), verification=config.verification)
        return {"points": t.points, "error": t.error, "obs_point": t.obs_point, "obs_image": t.obs_image,
                "obs_kp": t.obs_kp}

    tr = stages.run("triangulate", _digest(in_key, cfg_key, "triangulate"), tri)
    report["stages"]["triangulate"]["points"] = int(len(tr["points"]))
    if len(tr["points"]) == 0:
        raise ReconstructionError(f"{cap.path}: COLMAP triangulated no points from {len(kp['index_matches'])} "
                                  "matches (too few verified matches per pair?)")
    obs_xy_coarse = np.stack([kps[i][k] for i, k in zip(tr["obs_image"], tr["obs_kp"], strict=True)]) + 0.5

    points = tr["points"]
    if config.refine:
        def fine():
            ref = greedy_reference_nodes([len(k) for k in kps], tr["obs_point"], tr["obs_image"], tr["obs_kp"])
            with _bar(len(tr["obs_point"]) - len(ref), "fine matching", progress) as bar:  # non-reference rows
                target = fine_match_tracks(loftr, maps(), kps, tr["obs_point"], tr["obs_image"], tr["obs_kp"], ref,
                                           progress=bar.update)
            return {"ref_row": ref, "target_xy": target}

        fm = stages.run("fine", _digest(in_key, cfg_key, "fine"), fine)

        def depth():
            refined, sol = refine_depths(points, cap.K, cap.T_cam_obj, tr["obs_point"], tr["obs_image"],
                                         obs_xy_coarse, fm["target_xy"], fm["ref_row"], config.depth)
            return {"points": refined, "depth": sol.depth, "status": sol.status, "cost0": sol.cost0, "cost": sol.cost}

        dp = stages.run("depth", _digest(in_key, cfg_key, "depth"), depth)
        points = dp["points"]
        report["stages"]["depth"].update(converged=int((dp["status"] == 0).sum()), tracks=int(len(dp["status"])),
                                         mean_cost_before=float(np.mean(dp["cost0"])),
                                         mean_cost_after=float(np.mean(dp["cost"])))

    # the model: filters, then features over every observation at the (refined) reprojections
    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    coarse_pts, _, _, _ = _postprocess(tr["points"], tr["obs_point"], tr["obs_image"], cap.box, config, report,
                                       "coarse")
    write_ply(out / "model_coarse.ply", coarse_pts)
    final, obs_point, obs_image, _ = _postprocess(points, tr["obs_point"], tr["obs_image"], cap.box, config,
                                                  report, "refined" if config.refine else "final")
    if len(final) == 0:
        raise ReconstructionError(f"{cap.path}: no point lies in the box of box3d_corners.txt (of "
                                  f"{len(points)} triangulated)")
    obs_xy = reproject_observations(final, cap.K, cap.T_cam_obj, obs_point, obs_image)
    desc_c, desc_f, _ = average_features(*maps(), obs_point, obs_image, obs_xy, len(final),
                                         tuple(cap.images.shape[1:3]))
    provenance = {"builder": "sfm", "capture": str(cap.path.resolve()),
                  "capture_sha256": capture_fingerprint(cap.path, cap.names), "side": int(cap.images.shape[1]),
                  "backbone": encode_config(loftr.config.backbone), "weights": weights_id, "config": asdict(config),
                  "frames": list(cap.names)}
    xy_files = unresize_pixels(obs_xy, cap.scale)  # observations in `color/` pixels
    model = ObjectModel.from_observations(final, desc_c, desc_f, obs_point, obs_image, xy_files, frames=cap.names,
                                          provenance=provenance)
    model.save(out / "object_model", overwrite=True)
    write_ply(out / "model_refined.ply", final)
    report["stages"]["model"] = {"seconds": time.perf_counter() - t0, "points": model.num_points,
                                 "observations": int(len(obs_point))}
    report["points"] = model.num_points
    report["seconds"] = time.perf_counter() - t_all
    atomic_write_text(out / "report.json", json.dumps(report, indent=1, default=float) + "\n")
    return model, report
