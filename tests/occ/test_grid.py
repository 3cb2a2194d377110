"""Tests for hcp.occ.grid: volumes to rows and back."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hcp.occ.grid import grid_to_rows, rows_to_grid, softmax


def _slow_rows(probs, labels, valid, ignore_index=255):
    """Reference: walk the grid voxel by voxel in C order."""
    k, x, y, z = probs.shape
    rows, kept, index = [], [], []
    flat = 0
    for i in range(x):
        for j in range(y):
            for m in range(z):
                keep = True
                if labels is not None and labels[i, j, m] == ignore_index:
                    keep = False
                if valid is not None and not valid[i, j, m]:
                    keep = False
                if keep:
                    rows.append([probs[c, i, j, m] for c in range(k)])
                    kept.append(None if labels is None else labels[i, j, m])
                    index.append(flat)
                flat += 1
    return np.array(rows, dtype=probs.dtype).reshape(-1, k), kept, np.array(index)


def _volume(rng, shape=(4, 3, 5, 2), dtype=np.float32):
    raw = rng.random(shape)
    return (raw / raw.sum(axis=0, keepdims=True)).astype(dtype)


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
def test_rows_match_slow_reference_with_ignore_and_valid(dtype):
    rng = np.random.default_rng(0)
    probs = _volume(rng, dtype=dtype)
    labels = rng.integers(0, 4, size=(3, 5, 2)).astype(np.uint8)
    labels[rng.random((3, 5, 2)) < 0.3] = 255
    valid = rng.random((3, 5, 2)) < 0.7
    rows, kept, index = grid_to_rows(probs, labels, valid)
    want_rows, want_labels, want_index = _slow_rows(probs, labels, valid)
    assert rows.dtype == dtype
    assert rows.flags.c_contiguous
    np.testing.assert_array_equal(rows, want_rows)
    np.testing.assert_array_equal(kept, np.array(want_labels, dtype=np.uint8))
    np.testing.assert_array_equal(index, want_index)
    assert index.dtype == np.int64


def test_no_labels_no_mask_keeps_every_voxel():
    rng = np.random.default_rng(1)
    probs = _volume(rng)
    rows, kept, index = grid_to_rows(probs)
    assert kept is None
    np.testing.assert_array_equal(index, np.arange(3 * 5 * 2))
    np.testing.assert_array_equal(rows, probs.reshape(4, -1).T)
    assert rows.flags.c_contiguous


def test_valid_only():
    rng = np.random.default_rng(2)
    probs = _volume(rng)
    valid = rng.random((3, 5, 2)) < 0.5
    rows, kept, index = grid_to_rows(probs, valid=valid)
    want_rows, _, want_index = _slow_rows(probs, None, valid)
    assert kept is None
    np.testing.assert_array_equal(rows, want_rows)
    np.testing.assert_array_equal(index, want_index)


def test_custom_ignore_index():
    probs = _volume(np.random.default_rng(3))
    labels = np.zeros((3, 5, 2), dtype=np.int64)
    labels[0, 0, 0] = -1
    _, kept, index = grid_to_rows(probs, labels, ignore_index=-1)
    assert index[0] == 1 and kept.size == 29


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
def test_logits_become_softmax_rows_summing_to_one(dtype):
    rng = np.random.default_rng(4)
    logits = (rng.normal(size=(5, 3, 4, 2)) * 30).astype(dtype)
    rows, _, _ = grid_to_rows(logits, logits=True)
    assert rows.dtype == (np.float64 if dtype == np.float64 else np.float32)
    np.testing.assert_allclose(rows.sum(axis=1), 1.0, rtol=1e-6)
    want = np.exp(logits.astype(np.float64) - logits.max(axis=0).astype(np.float64))
    want = (want / want.sum(axis=0)).reshape(5, -1).T
    np.testing.assert_allclose(rows, want, rtol=1e-5, atol=1e-7)


def test_softmax_is_stable_for_huge_logits():
    p = softmax(np.array([[1e4, -1e4], [1e4 + np.log(3.0), 0.0]]), axis=0)
    np.testing.assert_allclose(p, [[0.25, 0.0], [0.75, 1.0]], atol=1e-12)
    assert np.isfinite(p).all()


def test_softmax_rejects_integer_logits():
    with pytest.raises(TypeError, match="logits"):
        softmax(np.array([1, 2]))


def test_round_trip_rows_to_grid_restores_kept_voxels():
    rng = np.random.default_rng(5)
    probs = _volume(rng)
    labels = rng.integers(0, 4, size=(3, 5, 2)).astype(np.uint8)
    labels[rng.random((3, 5, 2)) < 0.4] = 255
    rows, kept, index = grid_to_rows(probs, labels)
    back = rows_to_grid(rows, index, (3, 5, 2), fill=np.nan)
    keep = labels != 255
    np.testing.assert_array_equal(back[:, keep], probs[:, keep])
    assert np.isnan(back[:, ~keep]).all()
    label_back = rows_to_grid(kept, index, (3, 5, 2), fill=255)
    np.testing.assert_array_equal(label_back, labels)


@settings(max_examples=40, deadline=None)
@given(
    shape=st.tuples(*(st.integers(1, 4) for _ in range(3))),
    n_classes=st.integers(1, 5),
    seed=st.integers(0, 2**32 - 1),
)
def test_round_trip_property(shape, n_classes, seed):
    rng = np.random.default_rng(seed)
    probs = rng.random((n_classes, *shape)).astype(np.float32)
    valid = rng.random(shape) < 0.5
    rows, _, index = grid_to_rows(probs, valid=valid)
    back = rows_to_grid(rows, index, shape, fill=-1.0)
    np.testing.assert_array_equal(back[:, valid], probs[:, valid])
    assert (back[:, ~valid] == -1.0).all()


def test_works_on_a_memory_map(tmp_path):
    probs = _volume(np.random.default_rng(6))
    np.save(tmp_path / "p.npy", probs)
    mapped = np.load(tmp_path / "p.npy", mmap_mode="r")
    rows, _, _ = grid_to_rows(mapped)
    np.testing.assert_array_equal(rows, probs.reshape(4, -1).T)
    assert type(rows) is np.ndarray


# --- bad inputs -------------------------------------------------------------------------------


def test_rejects_3d_probs():
    with pytest.raises(ValueError, match=r"probs: expected shape \(K, X, Y, Z\)"):
        grid_to_rows(np.zeros((2, 3, 4)))


def test_rejects_integer_probs():
    with pytest.raises(TypeError, match="probs: dtype int64"):
        grid_to_rows(np.zeros((2, 1, 1, 1), dtype=np.int64))


def test_rejects_label_shape_mismatch():
    with pytest.raises(ValueError, match=r"labels: shape \(1, 1, 2\) does not match"):
        grid_to_rows(np.zeros((2, 1, 1, 1)), np.zeros((1, 1, 2), dtype=np.uint8))


def test_rejects_float_labels():
    with pytest.raises(TypeError, match="labels: dtype float64"):
        grid_to_rows(np.zeros((2, 1, 1, 1)), np.zeros((1, 1, 1)))


def test_rejects_label_out_of_range_naming_position_and_value():
    labels = np.zeros((2, 2, 2), dtype=np.uint8)
    labels[1, 0, 1] = 7
    with pytest.raises(
        ValueError, match=r"labels: value 7 at position \(1, 0, 1\) is outside 0..2"
    ):
        grid_to_rows(np.zeros((3, 2, 2, 2)), labels)


def test_rejects_negative_label():
    labels = np.zeros((1, 1, 2), dtype=np.int16)
    labels[0, 0, 1] = -3
    with pytest.raises(ValueError, match=r"value -3 at position \(0, 0, 1\)"):
        grid_to_rows(np.zeros((3, 1, 1, 2)), labels)


def test_rejects_non_bool_valid():
    with pytest.raises(TypeError, match="valid: dtype uint8"):
        grid_to_rows(np.zeros((2, 1, 1, 1)), valid=np.ones((1, 1, 1), dtype=np.uint8))


def test_rejects_valid_shape_mismatch():
    with pytest.raises(ValueError, match="valid: shape"):
        grid_to_rows(np.zeros((2, 1, 1, 1)), valid=np.ones((1, 2, 1), dtype=bool))


def test_rows_to_grid_rejects_index_length_mismatch():
    with pytest.raises(ValueError, match="index: length 1 does not match"):
        rows_to_grid(np.zeros(2), np.array([0]), (2,))


def test_rows_to_grid_rejects_index_outside_grid():
    with pytest.raises(ValueError, match="index: value 4 at position 1 is outside 0..3"):
        rows_to_grid(np.zeros(2), np.array([0, 4]), (2, 2))


def test_rows_to_grid_rejects_duplicate_index():
    with pytest.raises(ValueError, match="duplicate"):
        rows_to_grid(np.zeros(2), np.array([1, 1]), (2, 2))


def test_rows_to_grid_rejects_float_index():
    with pytest.raises(TypeError, match="index"):
        rows_to_grid(np.zeros(2), np.array([0.0, 1.0]), (2,))


def test_rows_to_grid_rejects_unrepresentable_fill():
    with pytest.raises(ValueError, match="fill: 300"):
        rows_to_grid(np.zeros(1, dtype=np.uint8), np.array([0]), (2,), fill=300)
    with pytest.raises(ValueError, match="fill: nan"):
        rows_to_grid(np.zeros(1, dtype=np.int32), np.array([0]), (2,), fill=np.nan)


def test_rows_to_grid_rejects_3d_values():
    with pytest.raises(ValueError, match="values: expected shape"):
        rows_to_grid(np.zeros((1, 2, 2)), np.array([0]), (2,))


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
@pytest.mark.parametrize("masks", ["none", "labels", "labels+valid"])
@pytest.mark.parametrize("logits", [False, True])
def test_f_ordered_rows_hold_the_same_values(dtype, masks, logits):
    rng = np.random.default_rng(4)
    probs = _volume(rng, dtype=dtype)
    labels = valid = None
    if masks != "none":
        labels = rng.integers(0, 4, size=(3, 5, 2)).astype(np.uint8)
        labels[rng.random((3, 5, 2)) < 0.3] = 255
    if masks == "labels+valid":
        valid = rng.random((3, 5, 2)) < 0.7
    c_rows = grid_to_rows(probs, labels, valid, logits=logits)
    f_rows = grid_to_rows(probs, labels, valid, logits=logits, order="F")
    assert f_rows.rows.flags.f_contiguous and f_rows.rows.dtype == c_rows.rows.dtype
    assert f_rows.rows.tobytes(order="C") == c_rows.rows.tobytes()
    np.testing.assert_array_equal(f_rows.index, c_rows.index)
    if labels is not None:
        np.testing.assert_array_equal(f_rows.labels, c_rows.labels)


def test_plane_buffer_is_reused_and_grows():
    from hcp.occ.grid import PlaneBuffer

    rng = np.random.default_rng(5)
    buffer = PlaneBuffer()
    columns = rng.random((3, 50)).astype(np.float32)
    first = buffer.take(columns, np.array([0, 7, 49]))
    memory = buffer.memory
    np.testing.assert_array_equal(first, columns[:, [0, 7, 49]])
    second = buffer.take(columns, np.array([1, 2]))
    assert buffer.memory is memory  # smaller: the same memory
    np.testing.assert_array_equal(second, columns[:, [1, 2]])
    third = buffer.take(columns, np.arange(50))
    np.testing.assert_array_equal(third, columns)
    assert third.flags.c_contiguous


def test_rejects_unknown_order():
    with pytest.raises(ValueError, match="order"):
        grid_to_rows(np.full((2, 1, 1, 1), 0.5), order="A")
