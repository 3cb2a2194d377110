"""PlaneRows: rows kept as float16 class planes, read without gathering them (hcp._plane_rows)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hcp._plane_rows import PlaneRows, plane_row_sums
from hcp._validation import check_probability_values
from hcp.calibration import float16_codes


def random_planes(rng, n_classes, n_voxels):
    logits = rng.normal(size=(n_classes, n_voxels)) * 2.0
    probs = np.exp(logits - logits.max(axis=0))
    return (probs / probs.sum(axis=0)).astype(np.float16)


def reference_sums(planes):
    """Obviously correct: each voxel's float16 values summed exactly, left to right, in float64."""
    wide = planes.astype(np.float64)
    total = np.zeros(planes.shape[1])
    for k in range(planes.shape[0]):
        total += wide[k]
    return total


@pytest.mark.parametrize("n_voxels", [1, 7, 16384, 16385, 40000])
def test_plane_row_sums_equal_the_exact_sums_to_float32_rounding(n_voxels):
    rng = np.random.default_rng(n_voxels)
    planes = random_planes(rng, 20, n_voxels)
    planes[:, :3] = 0.0  # zero rows, and subnormals in the next ones
    planes[0, 3 : 3 + min(4, max(0, n_voxels - 3))] = np.float16(6e-8)
    sums = plane_row_sums(planes)
    assert sums.dtype == np.float32 and sums.shape == (n_voxels,)
    # 20 float32 additions of values summing to about 1: at most ~20 float32 ulps off
    np.testing.assert_allclose(sums, reference_sums(planes), rtol=0, atol=20 * 2.0**-24)


@pytest.mark.parametrize("bad", [-0.0, -1e-3, -6e-8, np.nan, np.inf, -np.inf, 65504.0])
def test_plane_row_sums_send_any_negative_or_non_finite_entry_far_off_one(bad):
    rng = np.random.default_rng(1)
    planes = random_planes(rng, 5, 100)
    planes[3, 42] = bad
    sums = plane_row_sums(planes)
    assert sums[42] >= 2.0**15  # far outside 1 ± 0.01
    assert np.all(np.abs(np.delete(sums, 42) - 1) < 0.01)


def test_plane_row_sums_refuse_other_dtypes():
    with pytest.raises(TypeError, match="float16"):
        plane_row_sums(np.ones((3, 4), dtype=np.float32))
    with pytest.raises(TypeError, match="float16"):
        PlaneRows(np.ones(4, dtype=np.float16), np.arange(2))


def test_plane_rows_read_like_the_gathered_rows():
    rng = np.random.default_rng(2)
    planes = random_planes(rng, 6, 500)
    index = np.flatnonzero(rng.random(500) < 0.6)
    labels = rng.integers(0, 6, index.size)
    gathered = planes[:, index].T  # the rows grid_to_rows would give
    rows = PlaneRows(planes, index)
    assert rows.shape == gathered.shape and rows.dtype == np.float16 and len(rows) == index.size
    some = np.array([0, 5, 5, index.size - 1])
    np.testing.assert_array_equal(rows[some], gathered[some])
    np.testing.assert_array_equal(rows[labels == 2], gathered[labels == 2])
    np.testing.assert_array_equal(rows.label_codes(labels),
                                  gathered[np.arange(index.size), labels].view(np.uint16))
    np.testing.assert_array_equal(float16_codes(rows, labels),
                                  float16_codes(np.ascontiguousarray(gathered), labels))
    np.testing.assert_array_equal(np.asarray(rows), gathered)
    np.testing.assert_array_equal(rows.materialize(), gathered)
    # once gathered, every read comes from the gathered rows
    np.testing.assert_array_equal(rows[some], gathered[some])
    np.testing.assert_array_equal(rows.label_codes(labels),
                                  gathered[np.arange(index.size), labels].view(np.uint16))


def test_plane_rows_use_the_given_gather_once():
    rng = np.random.default_rng(3)
    planes = random_planes(rng, 4, 50)
    index = np.arange(0, 50, 2)
    calls = []

    def gather():
        calls.append(1)
        return np.take(planes, index, axis=1).T

    rows = PlaneRows(planes, index, gather=gather)
    first, second = rows.materialize(), rows.materialize()
    assert first is second and len(calls) == 1


def error_of(function, *args):
    with pytest.raises(ValueError) as caught:
        function(*args)
    return str(caught.value)


@pytest.mark.parametrize("fraction", [0.9, 0.1])  # the planes' sums, and the gathered rows
@pytest.mark.parametrize("bad", ["sum", "nan", "negative", "inf"])
def test_check_values_raise_the_error_of_the_gathered_rows(fraction, bad):
    rng = np.random.default_rng(4)
    planes = random_planes(rng, 5, 3000)
    index = np.flatnonzero(rng.random(3000) < fraction)
    row = index.size // 2
    voxel = index[row]
    planes[:, voxel] = {"sum": [0.5, 0.2, 0.2, 0.0, 0.0], "nan": [0.5, np.nan, 0.5, 0, 0],
                        "negative": [0.5, 0.6, -0.1, 0, 0], "inf": [0, 0, np.inf, 0, 0]}[bad]
    gathered = planes[:, index].T
    expected = error_of(check_probability_values, gathered, "scan probabilities", 100)
    assert f"row {row + 100}" in expected
    got = error_of(PlaneRows(planes, index).check_values, "scan probabilities", 100)
    assert got == expected


@pytest.mark.parametrize("fraction", [0.9, 0.1])
def test_check_values_ignore_voxels_that_are_not_kept(fraction):
    rng = np.random.default_rng(5)
    planes = random_planes(rng, 5, 3000)
    kept = rng.random(3000) < fraction
    dropped = np.flatnonzero(~kept)
    planes[1, dropped[::3]] = np.nan
    planes[2, dropped[1::3]] = -0.5
    planes[:, dropped[2::3]] = 0.0
    PlaneRows(planes, np.flatnonzero(kept)).check_values("scan")  # no error
    PlaneRows(planes, np.empty(0, dtype=np.int64)).check_values("scan")


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_classes=st.integers(2, 9),
       n_voxels=st.integers(1, 300), fraction=st.floats(0.0, 1.0),
       scale=st.floats(0.97, 1.03))
def test_check_values_accept_and_refuse_what_the_gathered_rows_do(seed, n_classes, n_voxels,
                                                                   fraction, scale):
    rng = np.random.default_rng(seed)
    planes = (random_planes(rng, n_classes, n_voxels).astype(np.float32) * scale).astype(
        np.float16)
    index = np.flatnonzero(rng.random(n_voxels) < fraction)
    gathered = planes[:, index].T
    try:
        check_probability_values(gathered, "p")
        expected = None
    except ValueError as error:
        expected = str(error)
    try:
        PlaneRows(planes, index).check_values("p")
        got = None
    except ValueError as error:
        got = str(error)
    if expected is None or got is None:
        # Both must agree, except where a sum lies within float32 rounding of the tolerance
        # edge (the two sum in different orders).
        sums = reference_sums(gathered.T)
        near_edge = np.abs(np.abs(sums - 1) - 0.01) < 1e-6
        assert got == expected or near_edge.any()
    else:
        assert got == expected  # a refusal is always worded by the gathered rows' check


def test_take_rows_keeps_each_layout_and_equals_fancy_indexing():
    from hcp._plane_rows import take_rows

    rows = np.random.default_rng(0).random((50, 6)).astype(np.float16)
    index = np.array([7, 0, 49, 7, 13])
    for layout in (rows, np.asfortranarray(rows), rows[:, ::2]):
        taken = take_rows(layout, index)
        np.testing.assert_array_equal(taken, layout[index])
        # the gathered rows of class planes stay F-ordered (each column contiguous)
        assert taken.flags.f_contiguous == (layout.flags.f_contiguous
                                            and not layout.flags.c_contiguous)
