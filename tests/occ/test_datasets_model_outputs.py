"""Tests for hcp.occ.datasets.model_outputs: probability files and scan pairing."""

from __future__ import annotations

import numpy as np
import pytest

from hcp.occ.datasets.model_outputs import (
    list_scans,
    pair_scans,
    read_probabilities,
    write_probabilities,
)


def _probs(dtype=np.float32, seed=0):
    raw = np.random.default_rng(seed).random((3, 4, 2, 2))
    return (raw / raw.sum(axis=0)).astype(dtype)


@pytest.mark.parametrize("dtype", [np.float16, np.float32])
def test_npy_round_trip_is_memory_mapped(tmp_path, dtype):
    probs = _probs(dtype)
    write_probabilities(tmp_path / "000000.npy", probs)
    mapped = read_probabilities(tmp_path / "000000.npy")
    assert isinstance(mapped, np.memmap) and not mapped.flags.writeable
    assert mapped.dtype == dtype
    np.testing.assert_array_equal(mapped, probs)
    loaded = read_probabilities(tmp_path / "000000.npy", mmap=False)
    assert not isinstance(loaded, np.memmap)
    np.testing.assert_array_equal(loaded, probs)


@pytest.mark.parametrize("compressed", [False, True])
def test_npz_round_trip(tmp_path, compressed):
    probs = _probs()
    write_probabilities(tmp_path / "a.npz", probs, compressed=compressed)
    with np.load(tmp_path / "a.npz") as archive:
        assert archive.files == ["probs"]
    np.testing.assert_array_equal(read_probabilities(tmp_path / "a.npz"), probs)


def test_npz_logits_key_gets_softmax(tmp_path):
    logits = np.random.default_rng(1).normal(size=(3, 2, 2, 2)).astype(np.float16)
    np.savez(tmp_path / "a.npz", logits=logits)
    probs = read_probabilities(tmp_path / "a.npz")
    assert probs.dtype == np.float32
    want = np.exp(logits.astype(np.float64))
    want /= want.sum(axis=0)
    np.testing.assert_allclose(probs, want, rtol=1e-5)


def test_single_unnamed_array_and_explicit_logits(tmp_path):
    logits = np.random.default_rng(2).normal(size=(3, 2, 2, 2)).astype(np.float32)
    np.savez(tmp_path / "a.npz", logits)
    np.testing.assert_array_equal(read_probabilities(tmp_path / "a.npz"), logits)
    np.testing.assert_allclose(
        read_probabilities(tmp_path / "a.npz", logits=True).sum(axis=0), 1.0, rtol=1e-6
    )
    np.save(tmp_path / "b.npy", logits)
    np.testing.assert_allclose(
        read_probabilities(tmp_path / "b.npy", logits=True).sum(axis=0), 1.0, rtol=1e-6
    )


def test_logits_key_can_be_overridden(tmp_path):
    probs = _probs()
    np.savez(tmp_path / "a.npz", logits=probs)
    np.testing.assert_array_equal(read_probabilities(tmp_path / "a.npz", logits=False), probs)


def test_rejects_both_keys(tmp_path):
    np.savez(tmp_path / "a.npz", probs=_probs(), logits=_probs())
    with pytest.raises(ValueError, match="both 'probs' and 'logits'"):
        read_probabilities(tmp_path / "a.npz")


def test_rejects_several_unnamed_arrays(tmp_path):
    np.savez(tmp_path / "a.npz", x=_probs(), y=_probs())
    with pytest.raises(ValueError, match=r"found \['x', 'y'\]"):
        read_probabilities(tmp_path / "a.npz")


def test_rejects_wrong_ndim(tmp_path):
    np.save(tmp_path / "a.npy", np.zeros((3, 4), dtype=np.float32))
    with pytest.raises(ValueError, match=r"a\.npy: expected a \(K, X, Y, Z\) array"):
        read_probabilities(tmp_path / "a.npy")


def test_rejects_integer_dtype(tmp_path):
    np.save(tmp_path / "a.npy", np.zeros((3, 1, 1, 1), dtype=np.int32))
    with pytest.raises(TypeError, match="dtype int32"):
        read_probabilities(tmp_path / "a.npy")


def test_rejects_unknown_suffix(tmp_path):
    (tmp_path / "a.pt").write_bytes(b"")
    with pytest.raises(ValueError, match="unsupported suffix '.pt'"):
        read_probabilities(tmp_path / "a.pt")
    with pytest.raises(ValueError, match="unsupported suffix"):
        write_probabilities(tmp_path / "a.pt", _probs())


def _touch(folder, *names):
    for name in names:
        path = folder / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"")


def test_list_scans_sorted_by_id(tmp_path):
    _touch(tmp_path, "000010.npy", "000000.npy", "000005.npy", "readme.txt")
    scans = list_scans(tmp_path)
    assert list(scans) == ["000000", "000005", "000010"]
    assert scans["000005"] == tmp_path / "000005.npy"


def test_list_scans_occ3d_layout_with_custom_id(tmp_path):
    _touch(tmp_path, "scene-1/tok-b/labels.npz", "scene-1/tok-a/labels.npz")
    scans = list_scans(tmp_path, "*/*/labels.npz", scan_id=lambda p: p.parent.as_posix())
    assert list(scans) == ["scene-1/tok-a", "scene-1/tok-b"]


def test_list_scans_recursive_and_duplicates(tmp_path):
    _touch(tmp_path, "08/000000.npy", "09/000000.npy")
    assert list(list_scans(tmp_path, recursive=True)) == ["08/000000", "09/000000"]
    with pytest.raises(ValueError, match="scan id '000000' comes from both"):
        list_scans(tmp_path, recursive=True, scan_id=lambda p: p.stem)


def test_list_scans_rejects_missing_folder(tmp_path):
    with pytest.raises(ValueError, match="is not a directory"):
        list_scans(tmp_path / "nope")


def test_pair_scans(tmp_path):
    _touch(tmp_path / "probs", "000005.npy", "000000.npy")
    _touch(tmp_path / "labels", "000000.label", "000005.label", "000000.invalid")
    pairs = pair_scans(tmp_path / "probs", tmp_path / "labels")
    assert [(scan, p.name, lab.name) for scan, p, lab in pairs] == [
        ("000000", "000000.npy", "000000.label"),
        ("000005", "000005.npy", "000005.label"),
    ]


def test_pair_scans_lists_missing_and_extra(tmp_path):
    _touch(tmp_path / "probs", "000000.npy", "000005.npy", "000015.npy")
    _touch(tmp_path / "labels", "000000.label", "000010.label")
    with pytest.raises(ValueError) as error:
        pair_scans(tmp_path / "probs", tmp_path / "labels")
    message = str(error.value)
    assert "2 scan(s) without a label file ['000005', '000015']" in message
    assert "1 scan(s) without a probability file ['000010']" in message


def test_read_label_array_reads_integer_volumes_and_names_bad_files(tmp_path):
    from hcp.occ.datasets.model_outputs import read_label_array

    good = tmp_path / "good.npy"
    np.save(good, np.arange(8, dtype=np.uint16).reshape(2, 2, 2))
    np.testing.assert_array_equal(read_label_array(good), np.arange(8).reshape(2, 2, 2))
    flat = tmp_path / "flat.npy"
    np.save(flat, np.zeros(4, dtype=np.uint8))
    with pytest.raises(ValueError, match=r"flat.npy: expected an integer \(X, Y, Z\) label"):
        read_label_array(flat)
    floats = tmp_path / "floats.npy"
    np.save(floats, np.zeros((1, 1, 1)))
    with pytest.raises(ValueError, match="floats.npy: expected an integer"):
        read_label_array(floats)
    empty = tmp_path / "empty.npy"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match="empty.npy: cannot read the file"):
        read_label_array(empty)
