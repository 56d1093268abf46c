"""A table of damaged captures: each gets one line naming the file and the problem from `onepose evaluate` and
`onepose train`, before any network is built or compiled, and nothing is written."""

import shutil

import cv2
import numpy as np
import pytest
from onepose_jax.cli.main import main


def _first(folder):
    return sorted(folder.iterdir())[0]


def _truncate(path):
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 3])


def _write_pose(path, T):
    np.savetxt(path, T)


def _scaled_pose(path):
    T = np.loadtxt(path)
    T[:3, :3] *= 1.1
    _write_pose(path, T)


def _nan_pose(path):
    T = np.loadtxt(path)
    T[0, 3] = np.nan
    _write_pose(path, T)


def _focal(path, value):
    K = np.loadtxt(path)
    K[0, 0] = value
    np.savetxt(path, K)


def _depth_8bit(path):
    cv2.imwrite(str(path), (cv2.imread(str(path), cv2.IMREAD_UNCHANGED) // 256).astype(np.uint8))


def _depth_half(path):
    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(path), cv2.resize(d, (d.shape[1] // 2, d.shape[0] // 2), interpolation=cv2.INTER_NEAREST))


def _crop_half(path):
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(path), cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2), interpolation=cv2.INTER_AREA))


# (case, what to damage relative to the first sequence, how, words the one line must hold)
CASES = [
    ("truncated crop", "color", _truncate, "cannot be decoded"),
    ("truncated full frame", "color_full", _truncate, "cannot be decoded"),
    ("non-rigid pose", "poses_ba", _scaled_pose, "rotation"),
    ("NaN pose", "poses_ba", _nan_pose, "non-finite"),
    ("text pose", "poses_ba", lambda p: p.write_text("not a pose\n"), "poses_ba"),
    ("NaN focal", "intrin_ba", lambda p: _focal(p, np.nan), "non-finite"),
    ("negative focal", "intrin_ba", lambda p: _focal(p, -500.0), "non-positive focal length"),
    ("8-bit depth", "depth", _depth_8bit, "single-channel uint16"),
    ("truncated depth", "depth", _truncate, "uint16 PNG"),
    ("depth of half the frame's size", "depth", _depth_half, "but its frame"),
    ("crop of half its K's size", "color", _crop_half, "records crop_size"),
]


@pytest.fixture(scope="module")
def damaged(cereal_capture, tmp_path_factory):
    """One copy of the shared capture per case, each with one file damaged: {case: (capture, damaged file)}."""
    root = tmp_path_factory.mktemp("damaged")
    out = {}
    for i, (case, folder, damage, _) in enumerate(CASES):
        cap = root / f"{i:02d}" / cereal_capture.name
        shutil.copytree(cereal_capture, cap)
        seq = sorted(p for p in cap.iterdir() if (p / "color").is_dir())[0]
        target = _first(seq / folder)
        damage(target)
        out[case] = (cap, target)
    return out


@pytest.mark.parametrize("case,folder,damage,words", CASES, ids=[c[0] for c in CASES])
def test_damaged_capture_gives_one_line(damaged, tmp_path, capsys, monkeypatch, case, folder, damage, words):
    monkeypatch.delenv("ONEPOSE_DEBUG", raising=False)
    cap, target = damaged[case]
    commands = {
        "evaluate": ["evaluate", "--captures", str(cap), "--out", str(tmp_path / "e"), "--rendered", "2",
                     "--homography", "0", "--no-stereo", "--no-sift"],
        "train": ["train", "loftr", "--workdir", str(tmp_path / "t"), "--task.captures", str(cap),
                  "--task.size", "64", "--max-steps", "1", "--no-tensorboard"],
    }
    for name, argv in commands.items():
        assert main(argv) == 1, (case, name)
        err = capsys.readouterr().err
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"onepose {argv[0]}: error: "), (case, name, err)
        assert target.name in lines[0] and words in lines[0], (case, name, lines[0])
    assert not (tmp_path / "e").exists() and not (tmp_path / "t").exists()  # nothing ran, nothing written
