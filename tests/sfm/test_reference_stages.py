"""Our SfM stages against the torch reference's own functions on the same small inputs (recorded by
tests/sfm/fixtures/record_reference.py from a checkout of zju3dv/OnePose_Plus_Plus): exact for indices and
sets, float64 round-off for numbers."""

from pathlib import Path

import numpy as np
import pytest
from onepose_jax.sfm.keypoints import group_keypoints
from onepose_jax.sfm.pairs import covis_from_pose
from onepose_jax.sfm.postprocess import merge_close, track_length_threshold
from onepose_jax.sfm.refine import greedy_reference_nodes

FIXTURE = Path(__file__).parent / "fixtures" / "reference_stages.npz"


@pytest.fixture(scope="module")
def ref():
    with np.load(FIXTURE, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


@pytest.mark.parametrize("scene", ["ring30", "two_seqs", "short6", "three_seqs"])
@pytest.mark.parametrize("covis", [10, 4])
def test_covisibility_pairs_equal_the_reference(ref, scene, covis):
    """Same pairs in the same order, the unsorted-partition choice and the short-sequence fallback included."""
    T, seq = ref[f"pairs/{scene}/T"], ref[f"pairs/{scene}/sequence"]
    ours = covis_from_pose(T, seq, covis, 10.0)
    np.testing.assert_array_equal(ours, ref[f"pairs/{scene}/covis{covis}"])


def test_the_unsorted_partition_is_not_the_nearest_neighbours(ref):
    """The option for short captures differs from the reference's choice (so the default is really the quirk)."""
    T, seq = ref["pairs/ring30/T"], ref["pairs/ring30/sequence"]
    nearest = covis_from_pose(T, seq, 10, 10.0, every_neighbour=True)
    assert not np.array_equal(nearest, ref["pairs/ring30/covis10"])
    assert len(nearest) == 30 * 10  # each image's 10 nearest valid views


def test_keypoint_grouping_equals_the_reference(ref):
    pairs = ref["group/pairs"]
    matches = [ref[f"group/matches/{p}"] for p in range(len(pairs))]
    kps, scores, index = group_keypoints(6, pairs, matches)
    for i in range(6):
        np.testing.assert_array_equal(kps[i], ref[f"group/keypoints/{i}"])  # same keypoints in the same order
        np.testing.assert_allclose(scores[i], ref[f"group/scores/{i}"], rtol=1e-15)
    for p in range(len(pairs)):
        np.testing.assert_array_equal(index[p], ref[f"group/index_matches/{p}"])


def test_greedy_reference_nodes_equal_the_reference(ref):
    ours = greedy_reference_nodes([30] * 7, ref["greedy/obs_point"], ref["greedy/obs_image"], ref["greedy/obs_kp"])
    np.testing.assert_array_equal(ours, ref["greedy/ref_row"])


@pytest.mark.parametrize("case", ["tkl_all", "tkl_cut"])
def test_track_length_threshold_equals_the_reference(ref, case):
    L = track_length_threshold(ref[f"tkl/{case}/lengths"], int(ref[f"tkl/{case}/thr"]))
    assert L == int(ref[f"tkl/{case}/L"])


def test_merge_equals_the_reference(ref):
    groups = merge_close(ref["merge/points"], 1e-3)
    np.testing.assert_array_equal([len(g) for g in groups], ref["merge/group_sizes"])
    np.testing.assert_array_equal(np.concatenate(groups), ref["merge/groups"])
    merged = np.stack([ref["merge/points"][g].mean(0) for g in groups])
    np.testing.assert_allclose(merged, ref["merge/merged"], rtol=0, atol=1e-15)
