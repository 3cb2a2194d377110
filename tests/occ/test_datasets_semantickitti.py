"""Tests for hcp.occ.datasets.semantickitti: file formats, learning map, downsampling."""

from __future__ import annotations

import struct
from collections import Counter

import numpy as np
import pytest

from hcp.occ.datasets import semantickitti as sk

N_VOXELS = 256 * 256 * 32


def test_constants():
    assert sk.GRID_SHAPE == (256, 256, 32)
    assert len(sk.CLASS_NAMES) == sk.N_CLASSES == 20 == sk.CLASS_FREQUENCIES.shape[0]
    assert sk.CLASS_NAMES[7] == "bicyclist"
    assert sk.CLASS_FREQUENCIES[0] / sk.CLASS_FREQUENCIES.sum() == pytest.approx(0.931, abs=1e-3)
    assert set(sk.LEARNING_MAP) == set(sk.RAW_CLASS_NAMES)
    assert sk.SPLITS["val"] == ("08",)


def test_intrinsics_per_sequence():
    assert sk.camera_intrinsics("00")[0, 0] == 718.856
    assert sk.camera_intrinsics(3)[1, 2] == 172.854
    assert sk.camera_intrinsics(8).tolist() == [
        [707.0912, 0.0, 601.8873],
        [0.0, 707.0912, 183.1104],
        [0.0, 0.0, 1.0],
    ]
    assert sk.camera_intrinsics(21)[0, 2] == 607.1928
    with pytest.raises(ValueError, match="sequence"):
        sk.camera_intrinsics(22)


def test_learning_map_for_completion():
    raw = np.array(list(sk.RAW_CLASS_NAMES))
    mapped = dict(zip(raw.tolist(), sk.map_raw_labels(raw).tolist(), strict=True))
    assert mapped[0] == 0  # unlabeled stays empty
    assert mapped[1] == mapped[52] == mapped[99] == 255  # outlier, other-structure, -object
    assert mapped[60] == mapped[40] == 9  # lane-marking -> road
    assert (mapped[252], mapped[253], mapped[254], mapped[255]) == (1, 7, 6, 8)
    assert mapped[258] == mapped[18] == 4  # moving-truck -> truck
    for bus_like in (13, 16, 20, 256, 257, 259):
        assert mapped[bus_like] == 5
    # every learning class name matches the static raw class it comes from
    for raw_id in (10, 11, 15, 18, 20, 30, 31, 32, 40, 44, 48, 49, 50, 51, 70, 71, 72, 80, 81):
        assert sk.CLASS_NAMES[mapped[raw_id]] == sk.RAW_CLASS_NAMES[raw_id]


def test_raw_ids_from_labels_inverts_the_map():
    labels = np.array([*range(20), 255], dtype=np.uint8)
    np.testing.assert_array_equal(sk.map_raw_labels(sk.raw_ids_from_labels(labels)), labels)


def test_label_file_built_by_hand(tmp_path):
    values = np.zeros(N_VOXELS, dtype=np.uint16)
    values[0], values[1], values[33], values[N_VOXELS - 1] = 10, 252, 60, 99
    path = tmp_path / "000000.label"
    path.write_bytes(struct.pack(f"<{N_VOXELS}H", *values.tolist()))
    labels = sk.read_labels(path)
    assert labels.shape == (256, 256, 32) and labels.dtype == np.uint8
    assert labels[0, 0, 0] == 1 and labels[0, 0, 1] == 1
    assert labels[0, 1, 1] == 9  # flat 33 = (0, 1, 1): z is fastest
    assert labels[255, 255, 31] == 255
    assert int((labels == 0).sum()) == N_VOXELS - 4


def test_label_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    raw = rng.choice(np.array(list(sk.RAW_CLASS_NAMES)), size=sk.GRID_SHAPE).astype(np.uint16)
    sk.write_labels(tmp_path / "a.label", raw)
    assert (tmp_path / "a.label").stat().st_size == 4_194_304
    np.testing.assert_array_equal(sk.read_raw_labels(tmp_path / "a.label"), raw)
    np.testing.assert_array_equal(sk.read_labels(tmp_path / "a.label"), sk.map_raw_labels(raw))


def test_mask_bit_order_by_hand(tmp_path):
    data = bytearray(N_VOXELS // 8)
    data[0], data[1] = 0x80, 0x40  # voxel 0 and voxel 9
    path = tmp_path / "000000.invalid"
    path.write_bytes(bytes(data))
    mask = sk.read_mask(path)
    assert mask.dtype == np.bool_ and mask.shape == sk.GRID_SHAPE
    assert np.flatnonzero(mask).tolist() == [0, 9]
    out = tmp_path / "written.invalid"
    sk.write_mask(out, mask)
    written = out.read_bytes()
    assert len(written) == 262_144
    assert written[:2] == b"\x80\x40" and written[2:] == bytes(len(written) - 2)


def test_mask_round_trip(tmp_path):
    mask = np.random.default_rng(1).random(sk.GRID_SHAPE) < 0.3
    sk.write_mask(tmp_path / "m.bin", mask)
    np.testing.assert_array_equal(sk.read_mask(tmp_path / "m.bin"), mask)


def test_invalid_voxels_become_ignore(tmp_path):
    raw = np.full(sk.GRID_SHAPE, 40, dtype=np.uint16)
    invalid = np.zeros(sk.GRID_SHAPE, dtype=bool)
    invalid[3, 4, 5] = invalid[0, 0, 0] = True
    sk.write_labels(tmp_path / "a.label", raw)
    sk.write_mask(tmp_path / "a.invalid", invalid)
    labels = sk.read_labels(tmp_path / "a.label", tmp_path / "a.invalid")
    assert (labels[invalid] == 255).all() and (labels[~invalid] == 9).all()


def test_truncated_label_file_rejected(tmp_path):
    path = tmp_path / "short.label"
    path.write_bytes(bytes(4_194_302))
    with pytest.raises(ValueError, match=r"short\.label: file has 4194302 bytes, expected 4194304"):
        sk.read_labels(path)


def test_wrong_size_mask_rejected(tmp_path):
    path = tmp_path / "long.invalid"
    path.write_bytes(bytes(262_145))
    with pytest.raises(ValueError, match=r"long\.invalid: file has 262145 bytes, expected 262144"):
        sk.read_mask(path)


def test_unknown_raw_id_rejected_with_file_id_and_voxel(tmp_path):
    raw = np.zeros(sk.GRID_SHAPE, dtype=np.uint16)
    raw[0, 2, 3] = 77
    raw[5, 0, 0] = 77
    sk.write_labels(tmp_path / "bad.label", raw)
    with pytest.raises(
        ValueError,
        match=r"bad\.label: unknown raw label id 77, first at voxel "
        r"\(0, 2, 3\) \(flat index 67\)",
    ):
        sk.read_labels(tmp_path / "bad.label")


def test_write_labels_rejects_wrong_shape_and_range(tmp_path):
    with pytest.raises(ValueError, match="raw_ids: shape"):
        sk.write_labels(tmp_path / "a.label", np.zeros((256, 256, 16), dtype=np.uint16))
    raw = np.zeros(sk.GRID_SHAPE, dtype=np.int32)
    raw[1, 1, 1] = 70000
    with pytest.raises(ValueError, match=r"raw_ids: value 70000 at position \(1, 1, 1\)"):
        sk.write_labels(tmp_path / "a.label", raw)


def test_write_mask_rejects_non_bool(tmp_path):
    with pytest.raises(TypeError, match="mask: dtype"):
        sk.write_mask(tmp_path / "a.bin", np.zeros(sk.GRID_SHAPE, dtype=np.uint8))


# --- downsampling -----------------------------------------------------------------------------


def _slow_downsample(labels, factor):
    """Reference: the MonoScene rule, one block at a time."""
    x, y, z = (s // factor for s in labels.shape)
    out = np.zeros((x, y, z), dtype=np.uint8)
    for i in range(x):
        for j in range(y):
            for k in range(z):
                block = (
                    labels[
                        i * factor : (i + 1) * factor,
                        j * factor : (j + 1) * factor,
                        k * factor : (k + 1) * factor,
                    ]
                    .reshape(-1)
                    .tolist()
                )
                zeros, ignores = block.count(0), block.count(255)
                if zeros + ignores > 0.95 * factor**3:
                    out[i, j, k] = 0 if zeros > ignores else 255
                else:
                    counts = Counter(v for v in block if 0 < v < 255)
                    best = max(counts.values())
                    out[i, j, k] = min(v for v, c in counts.items() if c == best)
    return out


@pytest.mark.parametrize("factor", [2, 4, 8])
def test_downsample_matches_reference(factor):
    rng = np.random.default_rng(factor)
    shape = (16, 8, 8)
    labels = rng.choice([0, 0, 0, 0, 255, 1, 2, 3, 9, 13], size=shape).astype(np.uint8)
    labels[:8, :8, :8][rng.random((8, 8, 8)) < 0.9] = 0  # mostly-empty blocks too
    got = sk.downsample_labels(labels, factor)
    np.testing.assert_array_equal(got, _slow_downsample(labels, factor))


def test_downsample_ties():
    block = np.array([0, 0, 0, 0, 255, 255, 255, 255], dtype=np.uint8).reshape(2, 2, 2)
    assert sk.downsample_labels(block, 2).item() == 255  # 0/255 tie -> 255
    block = np.array([3, 3, 5, 5, 0, 0, 0, 0], dtype=np.uint8).reshape(2, 2, 2)
    assert sk.downsample_labels(block, 2).item() == 3  # semantic tie -> smallest


def test_downsample_full_grid_to_one_eighth():
    labels = np.zeros(sk.GRID_SHAPE, dtype=np.uint8)
    labels[:8, :8, :4] = 13
    small = sk.downsample_labels(labels, 8)
    assert small.shape == (32, 32, 4)
    assert small[0, 0, 0] == 13 and int((small != 0).sum()) == 1


def test_downsample_rejects_indivisible_shape():
    with pytest.raises(ValueError, match="not divisible by factor 8"):
        sk.downsample_labels(np.zeros((16, 16, 12), dtype=np.uint8), 8)


def test_downsample_rejects_values_above_255():
    labels = np.zeros((2, 2, 2), dtype=np.int32)
    labels[1, 1, 1] = 300
    with pytest.raises(ValueError, match=r"labels: value 300 at position \(1, 1, 1\)"):
        sk.downsample_labels(labels, 2)
