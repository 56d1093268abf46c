"""The object model: the one type that flows from SfM (or ground truth) to pose estimation and matcher training.

An object model is a point cloud of the object in its own frame with, per point, the backbone features that
OnePose++'s 2D-3D matcher attends to (SPEC 2.5: coarse 1/8 and fine 1/2 features averaged over the point's
observations), the point's track (which reference image saw it where), and provenance (how it was built, from
which capture, with which weights and config), so a result can always be traced back to its inputs.

    points       [N, 3]  float32  object frame, metres
    desc_coarse  [N, Cc] float32  averaged coarse features
    desc_fine    [N, Cf] float32  averaged fine features
    track_start  [N + 1] int64    observations of point n are rows track_start[n]:track_start[n + 1] of
    obs_frame    [M]     int32    index into `frames` of the image of each observation
    obs_xy       [M, 2]  float32  pixel (x, y) of each observation in that image (OpenCV centres)
    frames       M_f strings      the reference images, relative to the capture (`<sequence>/color/<name>.png`)
    provenance   dict             JSON-ready: "builder" ("ground-truth-depth", "sfm", "reference-import"),
                                  "side" (the side of the square reference views the features were
                                  computed at: queries are matched at this side), "backbone" (the config of
                                  the backbone that computed them), "capture" (its absolute path) and
                                  "capture_sha256" (`capture_fingerprint` of the reference images), "weights",
                                  "config", ... (free-form beyond these)

`side` reads the side back (for models written before it was recorded: the SfM's `image_size` or the
ground-truth model's `size`, where the config holds one). `reference_capture` gives the capture a model was
built from, checked to hold the same reference images, for the consumers that read it again (detection's
reference views, the SIFT baseline).

On disk (`save`, `load`) a model is a folder holding `object_model.json` (format, counts, frames, provenance)
and `object_model.npz` (the arrays), both written atomically; `load` checks the format version and every
array's shape, dtype and range and names the file and the problem (`ObjectModelError`).
"""

from __future__ import annotations

import io
import json
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from jaxtyping import Float, Int
from onepose_jax.ops.files import atomic_dir

FORMAT = "onepose-jax object model"
FORMAT_VERSION = 1
MANIFEST = "object_model.json"
ARRAYS = "object_model.npz"
_ARRAY_KEYS = ("points", "desc_coarse", "desc_fine", "track_start", "obs_frame", "obs_xy")


class ObjectModelError(ValueError):
    """An object model that is missing, of another format version, or inconsistent (names the file)."""


@dataclass(frozen=True, eq=False)
class ObjectModel:
    """Points, averaged features, tracks and provenance of one object (see the module docstring)."""

    points: Float[np.ndarray, "N 3"]
    desc_coarse: Float[np.ndarray, "N Cc"]
    desc_fine: Float[np.ndarray, "N Cf"]
    track_start: Int[np.ndarray, " N1"]
    obs_frame: Int[np.ndarray, " M"]
    obs_xy: Float[np.ndarray, "M 2"]
    frames: tuple[str, ...] = ()
    provenance: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _validate(self, "object model")

    # ------------------------------------------------------------------------------------------ views

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def side(self) -> int | None:
        """The side of the square reference views the point features were computed at (queries are matched
        at this side), or None where the provenance does not record it."""
        prov = self.provenance
        if prov.get("side") is not None:
            return int(prov["side"])
        cfg = prov.get("config") or {}
        legacy = cfg.get("image_size") if prov.get("builder") == "sfm" else cfg.get("size")
        return None if legacy is None else int(legacy)

    @property
    def track_lengths(self) -> Int[np.ndarray, " N"]:
        """Observations per point `[N]`."""
        return np.diff(self.track_start)

    def obs_point(self) -> Int[np.ndarray, " M"]:
        """The point of each observation `[M]` (inverse of `track_start`)."""
        return np.repeat(np.arange(self.num_points), self.track_lengths)

    def observed_in(self, frame: int | str) -> Int[np.ndarray, " K"]:
        """Indices of the points observed in reference image `frame` (an index into `frames`, or its name)."""
        if isinstance(frame, str):
            if frame not in self.frames:
                raise KeyError(f"{frame!r} is not a reference image of this model")
            frame = self.frames.index(frame)
        return np.unique(self.obs_point()[self.obs_frame == frame])

    @classmethod
    def from_observations(cls, points, desc_coarse, desc_fine, obs_point, obs_frame, obs_xy,
                          frames: Sequence[str] = (), provenance: dict | None = None) -> ObjectModel:
        """Build a model from observation rows in any order: `obs_point [M]` (the point of each row),
        `obs_frame [M]`, `obs_xy [M, 2]`; rows are grouped by point (stable), so `track_start` follows."""
        obs_point = np.asarray(obs_point, np.int64).reshape(-1)
        n = len(np.asarray(points))
        if obs_point.size and (obs_point.min() < 0 or obs_point.max() >= n):
            raise ObjectModelError(f"object model: observation point indices must lie in [0, {n})")
        order = np.argsort(obs_point, kind="stable")
        start = np.concatenate([[0], np.cumsum(np.bincount(obs_point, minlength=n))])
        return cls(points=points, desc_coarse=desc_coarse, desc_fine=desc_fine, track_start=start,
                   obs_frame=np.asarray(obs_frame).reshape(-1)[order], obs_xy=np.asarray(obs_xy).reshape(-1, 2)[order],
                   frames=tuple(frames), provenance=dict(provenance or {}))

    # ------------------------------------------------------------------------------------------ files

    def save(self, path: str | Path, *, overwrite: bool = False) -> Path:
        """Write the model folder `path` atomically (`object_model.json` + `object_model.npz`); returns it."""
        manifest = {"format": FORMAT, "version": FORMAT_VERSION, "num_points": self.num_points,
                    "num_observations": int(self.obs_frame.shape[0]), "coarse_dim": int(self.desc_coarse.shape[1]),
                    "fine_dim": int(self.desc_fine.shape[1]), "frames": list(self.frames),
                    "provenance": self.provenance}
        try:
            text = json.dumps(manifest, indent=1, sort_keys=True, allow_nan=False) + "\n"
        except (TypeError, ValueError) as err:
            raise ObjectModelError(f"{path}: provenance is not JSON-ready ({err})") from err
        buf = io.BytesIO()
        np.savez(buf, **{k: getattr(self, k) for k in _ARRAY_KEYS})

        def write(tmp: Path) -> None:
            (tmp / ARRAYS).write_bytes(buf.getvalue())
            (tmp / MANIFEST).write_text(text, encoding="utf-8")

        return atomic_dir(path, write, overwrite=overwrite, exists_error=ObjectModelError)

    @classmethod
    def load(cls, path: str | Path) -> ObjectModel:
        """Read and validate a model folder written by `save`; `ObjectModelError` names the file and problem."""
        path = Path(path)
        if not path.is_dir():
            raise ObjectModelError(f"{path}: no such object model folder")
        mfile, afile = path / MANIFEST, path / ARRAYS
        try:
            manifest = json.loads(mfile.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ObjectModelError(f"{path}: no {MANIFEST}; not an object model folder") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise ObjectModelError(f"{mfile}: not valid JSON ({err})") from None
        if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
            raise ObjectModelError(f"{mfile}: not an object model manifest (format {FORMAT!r} expected)")
        if manifest.get("version") != FORMAT_VERSION:
            raise ObjectModelError(f"{mfile}: object model version {manifest.get('version')!r}; this code reads "
                                   f"version {FORMAT_VERSION}")
        arrays = read_arrays(afile, missing=f"{path}: no {ARRAYS}")
        missing = [k for k in _ARRAY_KEYS if k not in arrays]
        if missing:
            raise ObjectModelError(f"{afile}: missing arrays {missing}")
        try:
            model = cls(**{k: arrays[k] for k in _ARRAY_KEYS}, frames=tuple(manifest.get("frames", ())),
                        provenance=dict(manifest.get("provenance") or {}))
        except ObjectModelError as err:
            raise ObjectModelError(f"{afile}: {str(err).removeprefix('object model: ')}") from None
        for key, value in (("num_points", model.num_points), ("num_observations", len(model.obs_frame)),
                           ("coarse_dim", model.desc_coarse.shape[1]), ("fine_dim", model.desc_fine.shape[1])):
            if manifest.get(key) != value:
                raise ObjectModelError(f"{mfile}: {key} is {manifest.get(key)!r} but the arrays have {value}")
        return model


def read_arrays(path: Path, missing: str) -> dict[str, np.ndarray]:
    """Every array of the .npz `path`; ObjectModelError `missing` when it does not exist, or naming the file when
    it cannot be read (truncated, not a zip, pickled objects)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise ObjectModelError(missing) from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
        raise ObjectModelError(f"{path}: cannot read the arrays ({type(err).__name__}: {err})") from None


def _validate(m: ObjectModel, where: str) -> None:
    """Cast the arrays to their dtypes (in place on the frozen instance) and check shapes, ranges, finiteness."""
    put = object.__setattr__
    dtypes = {"points": np.float32, "desc_coarse": np.float32, "desc_fine": np.float32, "track_start": np.int64,
              "obs_frame": np.int32, "obs_xy": np.float32}
    for k, dt in dtypes.items():
        a = np.asarray(getattr(m, k))
        if np.issubdtype(dt, np.integer) and a.size and not np.issubdtype(a.dtype, np.integer):
            raise ObjectModelError(f"{where}: {k} must hold integers, got {a.dtype}")
        put(m, k, np.ascontiguousarray(a, dt))
    n = m.points.shape[0] if m.points.ndim == 2 else -1
    if m.points.ndim != 2 or m.points.shape[1] != 3:
        raise ObjectModelError(f"{where}: points must be [N, 3], got shape {m.points.shape}")
    if n == 0:
        raise ObjectModelError(f"{where}: has no points")
    for k in ("desc_coarse", "desc_fine"):
        a = getattr(m, k)
        if a.ndim != 2 or a.shape[0] != n or a.shape[1] < 1:
            raise ObjectModelError(f"{where}: {k} must be [{n}, C] (one row per point), got shape {a.shape}")
    for k in ("points", "desc_coarse", "desc_fine", "obs_xy"):
        if not np.all(np.isfinite(getattr(m, k))):
            raise ObjectModelError(f"{where}: {k} has non-finite values")
    s = m.track_start
    if s.shape != (n + 1,) or s[0] != 0 or np.any(np.diff(s) < 0):
        raise ObjectModelError(f"{where}: track_start must be [{n + 1}] non-decreasing from 0, got shape {s.shape}")
    num_obs = int(s[-1])
    if m.obs_frame.shape != (num_obs,) or m.obs_xy.shape != (num_obs, 2):
        raise ObjectModelError(f"{where}: track_start counts {num_obs} observations but obs_frame has shape "
                               f"{m.obs_frame.shape} and obs_xy {m.obs_xy.shape}")
    if num_obs and (m.obs_frame.min() < 0 or m.obs_frame.max() >= len(m.frames)):
        raise ObjectModelError(f"{where}: obs_frame must index the {len(m.frames)} reference frames")
    put(m, "frames", tuple(str(f) for f in m.frames))
    if not isinstance(m.provenance, dict):
        raise ObjectModelError(f"{where}: provenance must be a dict, got {type(m.provenance).__name__}")


def capture_fingerprint(capture: str | Path, frames: Sequence[str]) -> str:
    """sha256 over the reference images `frames` (paths relative to the capture folder, as `ObjectModel.frames`):
    each one's name and bytes. Two captures that share a path but not their images differ here."""
    import hashlib

    capture = Path(capture)
    digest = hashlib.sha256()
    for name in frames:
        file = capture / name
        try:
            data = file.read_bytes()
        except OSError as err:
            raise ObjectModelError(f"{file}: reference image of the object model cannot be read ({err.strerror})") \
                from None
        digest.update(name.encode() + b"\0" + hashlib.sha256(data).hexdigest().encode() + b"\n")
    return digest.hexdigest()


def reference_capture(model: ObjectModel, capture: str | Path | None = None, what: str = "this") -> Path:
    """The capture folder `model` was built from: `capture` where given (the user names it), else the absolute
    path its provenance records. Either way it must hold the model's reference images as they were
    (`capture_fingerprint` against provenance's "capture_sha256", where recorded); ObjectModelError otherwise,
    saying what needs it (`what`) and how to name the capture."""
    prov = model.provenance
    if capture is None:
        if not prov.get("capture"):
            raise ObjectModelError(f"{what} needs the capture the object model was built from, and its provenance "
                                   "names none; name the capture folder (--capture)")
        capture = Path(prov["capture"])
    capture = Path(capture)
    if not capture.is_dir():
        raise ObjectModelError(f"{capture}: the object model's capture is not there ({what} reads its reference "
                               "images); name the capture folder (--capture)")
    want = prov.get("capture_sha256")
    if want and model.frames and capture_fingerprint(capture, model.frames) != want:
        raise ObjectModelError(f"{capture}: not the capture this object model was built from (its reference images "
                               f"differ); {what} needs that capture: name it with --capture")
    return capture
