"""Tests for hcp.occ.datasets.kitti360 (SSCBench-KITTI-360)."""

from __future__ import annotations

import numpy as np
import pytest

from hcp.occ.datasets import kitti360 as k360

N_VOXELS = 256 * 256 * 32


def test_constants():
    assert len(k360.CLASS_NAMES) == k360.N_CLASSES == 19
    assert k360.CLASS_NAMES[7] == "road" and k360.CLASS_NAMES[18] == "other-object"
    assert k360.GRID_SHAPE == (256, 256, 32) and k360.VOXEL_SIZE == 0.2
    assert k360.camera_intrinsics()[0].tolist() == [552.554261, 0.0, 682.049453]
    assert k360.SPLITS["test"] == ("09",)


def test_label_round_trip_with_invalid(tmp_path):
    rng = np.random.default_rng(0)
    labels = rng.integers(0, 19, size=k360.GRID_SHAPE).astype(np.uint8)
    labels[rng.random(k360.GRID_SHAPE) < 0.1] = 255
    invalid = rng.random(k360.GRID_SHAPE) < 0.2
    k360.write_labels(tmp_path / "a.label", labels)
    k360.write_invalid(tmp_path / "a.invalid", invalid)
    assert (tmp_path / "a.invalid").stat().st_size == N_VOXELS
    np.testing.assert_array_equal(k360.read_labels(tmp_path / "a.label"), labels)
    np.testing.assert_array_equal(k360.read_invalid(tmp_path / "a.invalid"), invalid)
    want = labels.copy()
    want[invalid] = 255
    np.testing.assert_array_equal(
        k360.read_labels(tmp_path / "a.label", tmp_path / "a.invalid"), want
    )


def test_invalid_is_one_byte_per_voxel_by_hand(tmp_path):
    data = bytearray(N_VOXELS)
    data[9] = 1
    (tmp_path / "a.invalid").write_bytes(bytes(data))
    assert np.flatnonzero(k360.read_invalid(tmp_path / "a.invalid")).tolist() == [9]


def test_label_little_endian_by_hand(tmp_path):
    data = bytearray(2 * N_VOXELS)
    data[2:4] = b"\x12\x00"  # voxel 1 = 18
    data[4:6] = b"\xff\x00"  # voxel 2 = 255
    (tmp_path / "a.label").write_bytes(bytes(data))
    assert k360.read_labels(tmp_path / "a.label").reshape(-1)[:4].tolist() == [0, 18, 255, 0]


def test_bit_packed_bin_round_trip(tmp_path):
    mask = np.zeros(k360.GRID_SHAPE, dtype=bool)
    mask.reshape(-1)[[0, 9]] = True
    k360.write_mask(tmp_path / "a.bin", mask)
    assert (tmp_path / "a.bin").read_bytes()[:2] == b"\x80\x40"
    np.testing.assert_array_equal(k360.read_mask(tmp_path / "a.bin"), mask)


def test_raw_ids_rejected(tmp_path):
    values = np.zeros(k360.GRID_SHAPE, dtype="<u2")
    values[0, 0, 5] = 40  # a SemanticKITTI raw id, not a class index
    values.tofile(tmp_path / "raw.label")
    with pytest.raises(ValueError, match=r"raw\.label: value 40 at position \(0, 0, 5\)"):
        k360.read_labels(tmp_path / "raw.label")


def test_invalid_values_other_than_0_1_rejected(tmp_path):
    data = bytearray(N_VOXELS)
    data[3] = 2
    (tmp_path / "a.invalid").write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"a\.invalid: value 2 at position \(0, 0, 3\)"):
        k360.read_invalid(tmp_path / "a.invalid")


def test_bit_packed_invalid_file_rejected_by_size(tmp_path):
    (tmp_path / "packed.invalid").write_bytes(bytes(N_VOXELS // 8))
    with pytest.raises(ValueError, match="file has 262144 bytes, expected 2097152"):
        k360.read_invalid(tmp_path / "packed.invalid")


def test_truncated_label_rejected(tmp_path):
    (tmp_path / "a.label").write_bytes(bytes(100))
    with pytest.raises(ValueError, match="file has 100 bytes, expected 4194304"):
        k360.read_labels(tmp_path / "a.label")


def test_write_labels_rejects_out_of_range(tmp_path):
    labels = np.zeros(k360.GRID_SHAPE, dtype=np.uint8)
    labels[0, 0, 0] = 19
    with pytest.raises(ValueError, match="labels: value 19"):
        k360.write_labels(tmp_path / "a.label", labels)
