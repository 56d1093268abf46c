"""data/pair.py: the typed pair, its validation and its batch form."""

import numpy as np
import pytest
from onepose_jax.data.pair import BATCH_KEYS, Pair, PairError, stack_pairs


def _pair(**change):
    K = np.array([[50.0, 0.0, 15.5], [0.0, 50.0, 11.5], [0.0, 0.0, 1.0]])
    T1 = np.eye(4)
    T1[0, 3] = 0.1
    base = dict(image0=np.zeros((24, 32)), image1=np.ones((24, 32)) * 0.5, K0=K, K1=K, T_cam0_obj=np.eye(4),
                T_cam1_obj=T1, depth0=np.full((24, 32), 2.0), name="unit")
    return Pair(**{**base, **change})


def test_arrays_and_stacking():
    p = _pair()
    a = p.arrays()
    assert tuple(a) == BATCH_KEYS and a["image0"].dtype == np.float32 and not a["is_homography"]
    assert (a["depth1"] == 0).all() and (a["H_0to1"] == 0).all()  # absent depth and homography are zeros
    np.testing.assert_allclose(p.T_cam1_cam0[0, 3], 0.1, rtol=1e-6)
    b = stack_pairs([p, _pair(H_0to1=np.eye(3))])
    assert b["image0"].shape == (2, 24, 32) and b["is_homography"].tolist() == [False, True]
    back = Pair.from_arrays({k: v[1] for k, v in b.items()})
    assert back.is_homography and (back.image1 == 0.5).all()
    with pytest.raises(PairError, match="different sizes"):
        stack_pairs([p, _pair(image1=np.zeros((16, 32)))])


def test_bad_pairs_name_the_problem():
    cases = {
        "image0 must be a grayscale image": dict(image0=np.zeros((24, 32, 3))),
        "image1 has non-finite": dict(image1=np.full((24, 32), np.nan)),
        "K1 must be finite 3x3 intrinsics": dict(K1=np.diag([-1.0, 1.0, 1.0])),
        "T_cam1_obj: rotation is not orthonormal": dict(T_cam1_obj=np.diag([2.0, 1.0, 1.0, 1.0])),
        "depth0 has shape \\(12, 16\\), image0 has \\(24, 32\\)": dict(depth0=np.ones((12, 16))),
        "depth0 must be finite and >= 0": dict(depth0=np.full((24, 32), -1.0)),
        "H_0to1 must be a finite 3x3": dict(H_0to1=np.eye(4)),
    }
    for message, change in cases.items():
        with pytest.raises(PairError, match=f"pair 'unit': {message}"):
            _pair(**change)
