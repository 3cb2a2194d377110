"""Tests for hcp.occ.datasets.nuscenes (Occ3D-nuScenes labels.npz)."""

from __future__ import annotations

import numpy as np
import pytest

from hcp.occ.datasets import nuscenes as occ3d


def _frame(seed=0):
    rng = np.random.default_rng(seed)
    semantics = rng.integers(0, 18, size=occ3d.GRID_SHAPE).astype(np.uint8)
    mask_lidar = (rng.random(occ3d.GRID_SHAPE) < 0.6).astype(np.uint8)
    mask_camera = (rng.random(occ3d.GRID_SHAPE) < 0.5).astype(np.uint8)
    return semantics, mask_lidar, mask_camera


def test_constants():
    assert occ3d.GRID_SHAPE == (200, 200, 16) and occ3d.VOXEL_SIZE == 0.4
    assert len(occ3d.CLASS_NAMES) == occ3d.N_CLASSES == 18
    assert occ3d.CLASS_NAMES[occ3d.EMPTY_CLASS] == "free"
    low, high = np.array(occ3d.POINT_CLOUD_RANGE[:3]), np.array(occ3d.POINT_CLOUD_RANGE[3:])
    np.testing.assert_allclose((high - low) / occ3d.VOXEL_SIZE, occ3d.GRID_SHAPE)


@pytest.mark.parametrize("mask", ["camera", "lidar", None])
def test_round_trip_each_mask(tmp_path, mask):
    semantics, mask_lidar, mask_camera = _frame()
    path = tmp_path / "labels.npz"
    occ3d.write_labels(path, semantics, mask_lidar, mask_camera)
    assert path.exists() and not (tmp_path / "labels.npz.npz").exists()
    labels = occ3d.read_labels(path, mask=mask)
    want = semantics.copy()
    if mask == "camera":
        want[mask_camera == 0] = 255
    elif mask == "lidar":
        want[mask_lidar == 0] = 255
    np.testing.assert_array_equal(labels, want)
    lidar, camera = occ3d.read_masks(path)
    assert lidar.dtype == camera.dtype == np.bool_
    np.testing.assert_array_equal(lidar, mask_lidar.astype(bool))
    np.testing.assert_array_equal(camera, mask_camera.astype(bool))


def test_reads_a_file_saved_the_occ3d_way(tmp_path):
    semantics, mask_lidar, mask_camera = _frame(1)
    path = tmp_path / "labels.npz"
    np.savez_compressed(path, semantics=semantics, mask_lidar=mask_lidar, mask_camera=mask_camera)
    want = semantics.copy()
    want[mask_camera == 0] = 255
    np.testing.assert_array_equal(occ3d.read_labels(path), want)


def test_missing_array_rejected(tmp_path):
    semantics, mask_lidar, _ = _frame()
    np.savez(tmp_path / "labels.npz", semantics=semantics, mask_lidar=mask_lidar)
    with pytest.raises(ValueError, match=r"missing arrays \['mask_camera'\]"):
        occ3d.read_labels(tmp_path / "labels.npz")


def test_wrong_shape_rejected(tmp_path):
    small = np.zeros((200, 200, 8), dtype=np.uint8)
    np.savez(tmp_path / "labels.npz", semantics=small, mask_lidar=small, mask_camera=small)
    with pytest.raises(ValueError, match=r"\[semantics\]: shape \(200, 200, 8\)"):
        occ3d.read_labels(tmp_path / "labels.npz")


def test_semantic_value_out_of_range_rejected(tmp_path):
    semantics, mask_lidar, mask_camera = _frame()
    semantics[1, 2, 3] = 18
    np.savez(
        tmp_path / "labels.npz", semantics=semantics, mask_lidar=mask_lidar, mask_camera=mask_camera
    )
    with pytest.raises(ValueError, match=r"value 18 at position \(1, 2, 3\)"):
        occ3d.read_labels(tmp_path / "labels.npz")


def test_bad_mask_name_rejected(tmp_path):
    occ3d.write_labels(tmp_path / "labels.npz", *_frame())
    with pytest.raises(ValueError, match="mask: 'radar'"):
        occ3d.read_labels(tmp_path / "labels.npz", mask="radar")


def test_write_rejects_mask_values_other_than_0_1(tmp_path):
    semantics, mask_lidar, mask_camera = _frame()
    mask_camera[0, 0, 0] = 2
    with pytest.raises(ValueError, match="mask_camera: value 2"):
        occ3d.write_labels(tmp_path / "labels.npz", semantics, mask_lidar, mask_camera)
