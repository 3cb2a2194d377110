import time
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rowdata import make_rows

from hcp import (
    ClassConditionalConformalClassifier,
    HierarchicalConformalClassifier,
    SplitConformalClassifier,
)
from hcp.calibration import float16_codes, lac_code_scores
from hcp.streaming import fit_streaming


def uneven_chunks(p, y, seed):
    cuts = np.sort(np.random.default_rng(seed).choice(np.arange(1, len(y)), 6, replace=False))
    bounds = np.r_[0, cuts, len(y)]
    return [(p[a:b], y[a:b]) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


MODELS = [
    lambda: SplitConformalClassifier(alpha=0.1),
    lambda: SplitConformalClassifier(alpha=0.2, score="aps"),
    lambda: ClassConditionalConformalClassifier(alpha=np.linspace(0.05, 0.3, 6)),
    lambda: HierarchicalConformalClassifier(alpha=0.15, rare_classes=[4, 5],
                                            occupied_alpha=0.1),
    lambda: HierarchicalConformalClassifier(alpha=0.15, rare_classes=[5], occupied_alpha=0.05,
                                            geometric_score="lac"),
    lambda: HierarchicalConformalClassifier(alpha=0.15, rare_classes=[5], occupied_alpha=0.05,
                                            geometric_score="occupied", empty_class=[0, 1]),
    # A looser gate (α_o = 0.2): classes 1 and 5 (4 too for the paper) fall back to CCCP.
    lambda: HierarchicalConformalClassifier(alpha=0.15, rare_classes=[4, 5],
                                            occupied_alpha=0.2),
    lambda: HierarchicalConformalClassifier(alpha=0.15, rare_classes=[4, 5],
                                            occupied_alpha=0.2, rule="paper"),
    lambda: HierarchicalConformalClassifier(alpha=0.15, rare_classes=[4, 5],
                                            occupied_alpha=0.2, unattainable="keep"),
]
FALLBACK_MODELS = MODELS[6:8]
FITTED = ["threshold_", "thresholds_", "occupied_thresholds_", "semantic_thresholds_",
          "fallback_thresholds_", "fallback_classes_", "occupied_alpha_", "semantic_alpha_",
          "occupied_hits_", "occupied_misses_", "class_counts_", "n_calibration_"]


@pytest.mark.filterwarnings("ignore:class .* is unattainable:UserWarning")
@pytest.mark.parametrize("make_model", FALLBACK_MODELS)
def test_the_fallback_models_fall_back(make_model):
    p, y = make_rows(5000, 6, seed=21, rare=[4, 5], empty_share=0.8, dtype=np.float16)
    assert 0 < make_model().fit(p, y).fallback_classes_.size < 5


@pytest.mark.filterwarnings("ignore:class .* is unattainable:UserWarning")
@pytest.mark.parametrize("make_model", MODELS)
@pytest.mark.parametrize("dtype", [np.float16, np.float32])
@pytest.mark.parametrize("max_candidates", [1, 4_000_000])
def test_streaming_equals_in_memory_bit_for_bit(make_model, dtype, max_candidates):
    p, y = make_rows(5000, 6, seed=21, rare=[4, 5], empty_share=0.8, dtype=dtype)
    chunks = uneven_chunks(p, y, seed=3)
    streamed = fit_streaming(make_model(), chunks, max_candidates=max_candidates)
    memory = make_model().fit(p, y)
    for name in FITTED:
        if hasattr(memory, name):
            a, b = np.asarray(getattr(memory, name)), np.asarray(getattr(streamed, name))
            assert a.tobytes() == b.tobytes(), name
    np.testing.assert_array_equal(streamed.predict_set(p), memory.predict_set(p))


def test_ties_and_negative_scores_are_selected_exactly():
    # raps with a big penalty gives scores > 1 and many ties; topk gives integer ties.
    p, y = make_rows(3000, 5, seed=2)
    p = np.round(p, 2)
    p = p / p.sum(axis=1, keepdims=True)
    for model in (SplitConformalClassifier(alpha=0.1, score="topk"),
                  ClassConditionalConformalClassifier(alpha=0.1, score="raps",
                                                      score_params={"penalty": 0.5})):
        streamed = fit_streaming(model.__class__(**model.get_params()),
                                 uneven_chunks(p, y, 1), max_candidates=1)
        memory = model.fit(p, y)
        np.testing.assert_array_equal(streamed.predict_set(p), memory.predict_set(p))


def test_bad_inputs():
    p, y = make_rows(100, 3, seed=0)
    with pytest.raises(TypeError, match="re-iterable"):
        fit_streaming(SplitConformalClassifier(), ((p, y) for _ in range(2)))
    with pytest.raises(ValueError, match="no chunks"):
        fit_streaming(SplitConformalClassifier(), [])
    with pytest.raises(ValueError, match="chunk 1 probabilities: has 2 classes"):
        fit_streaming(SplitConformalClassifier(), [(p, y), (p[:, :2], y)])
    bad = p.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="chunk 1 probabilities: non-finite value nan at row 3"):
        fit_streaming(SplitConformalClassifier(), [(p, y), (bad, y)])
    with pytest.raises(ValueError, match="chunk 0 labels: value 7"):
        fit_streaming(SplitConformalClassifier(), [(p, np.r_[7, y[1:]])])
    with pytest.raises(TypeError, match="not a \\(probabilities, labels\\) pair"):
        fit_streaming(SplitConformalClassifier(), [p])
    with pytest.raises(ValueError, match="estimator=None"):
        fit_streaming(SplitConformalClassifier(estimator=object()), [(p, y)])


class CountingChunks:
    """A re-iterable of chunks that counts how often each chunk is read."""

    def __init__(self, chunks):
        self.chunks, self.reads = chunks, 0

    def __iter__(self):
        for chunk in self.chunks:
            self.reads += 1
            yield chunk

    def per_chunk(self) -> float:
        return self.reads / len(self.chunks)


ESTIMATORS = {
    "scp": lambda: SplitConformalClassifier(alpha=0.1),
    "scp-aps": lambda: SplitConformalClassifier(alpha=0.2, score="aps"),
    "cccp": lambda: ClassConditionalConformalClassifier(alpha=np.linspace(0.05, 0.3, 6)),
    "hcp-kl": MODELS[3],
    "hcp-lac": MODELS[4],
    "hcp-occupied": MODELS[5],
}
# Reads of each chunk with the default max_candidates (rare-class rows fit under the cap).
# HCP's direct rule reads once more to compare its gated and CCCP set sizes.
READS = {
    # HCP: the first pass also counts every class's float16 codes, so the semantic pass
    # counts the direct rule's size check too (no size pass of its own)
    np.float16: {"scp": 1, "scp-aps": 2, "cccp": 1, "hcp-kl": 2, "hcp-lac": 2,
                 "hcp-occupied": 2},
    np.float32: {"scp": 2, "scp-aps": 2, "cccp": 2, "hcp-kl": 4, "hcp-lac": 4,
                 "hcp-occupied": 4},
}


def fit_both(name, p, y, chunks, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return (fit_streaming(ESTIMATORS[name](), chunks, **kwargs),
                ESTIMATORS[name]().fit(p, y))


@pytest.mark.parametrize("name", list(ESTIMATORS))
@pytest.mark.parametrize("dtype", [np.float16, np.float32])
def test_reads_per_chunk(name, dtype):
    # float16 LAC scores are counted exactly in one pass (SCP, CCCP; HCP's semantic level);
    # HCP's geometric level collects its rare-class rows in its first pass.
    p, y = make_rows(6000, 6, seed=22, rare=[4, 5], empty_share=0.8, dtype=dtype)
    chunks = CountingChunks(uneven_chunks(p, y, seed=4))
    streamed, memory = fit_both(name, p, y, chunks)
    assert streamed.to_json() == memory.to_json()
    assert chunks.per_chunk() == READS[dtype][name]


def test_memory_cap_falls_back_to_the_radix_selection():
    p, y = make_rows(6000, 6, seed=23, rare=[4, 5], empty_share=0.8, dtype=np.float16)
    rare_rows = int(np.isin(y, [4, 5]).sum())
    for cap, more_reads in ((rare_rows, False), (rare_rows - 1, True)):
        chunks = CountingChunks(uneven_chunks(p, y, seed=5))
        streamed, memory = fit_both("hcp-kl", p, y, chunks, max_candidates=cap)
        assert streamed.to_json() == memory.to_json()
        assert (chunks.per_chunk() > 2) == more_reads  # 2: gate, then semantic and size


@pytest.mark.filterwarnings("ignore:class .* is unattainable:UserWarning")
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(name=st.sampled_from(list(ESTIMATORS)), n=st.integers(30, 600),
       n_cuts=st.integers(0, 8), seed=st.integers(0, 10_000),
       dtypes=st.sampled_from(["float16", "float32", "mixed"]),
       cap=st.sampled_from([1, 7, 50, 4_000_000]))
def test_any_chunking_dtype_and_cap_gives_the_in_memory_model(name, n, n_cuts, seed, dtypes,
                                                               cap):
    rng = np.random.default_rng(seed)
    p, y = make_rows(n, 6, seed=seed, rare=[4, 5], empty_share=0.7, dtype=np.float16)
    p[: n // 4] = p[0]  # ties across chunks
    y[: n // 4] = y[0]
    y[:2] = [4, 5]  # every rare class has calibration rows
    cuts = np.sort(rng.choice(np.arange(1, n), min(n_cuts, n - 1), replace=False))
    bounds = np.r_[0, cuts, n]
    chunks = []
    for i, (a, b) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
        # float16 values are exact in float32: a mixed list holds the same rows.
        as32 = dtypes == "float32" or (dtypes == "mixed" and i % 2 == 1)
        chunks.append((p[a:b].astype(np.float32) if as32 else p[a:b], y[a:b]))
    streamed = fit_streaming(ESTIMATORS[name](), chunks, max_candidates=cap)
    memory = ESTIMATORS[name]().fit(p, y)
    assert streamed.to_json() == memory.to_json()


def test_code_scores_are_one_minus_each_float16_value():
    values = np.arange(1 << 16, dtype=np.uint32).astype(np.uint16).view(np.float16)
    finite = np.flatnonzero(np.isfinite(values))
    expected = [1.0 - float(v) for v in values[finite]]
    assert lac_code_scores()[finite].tolist() == expected
    P = np.array([[0.1, 0.9], [0.7, 0.3]], dtype=np.float16)
    assert lac_code_scores()[float16_codes(P, np.array([1, 0]))].tolist() == [
        1.0 - float(np.float16(0.9)), 1.0 - float(np.float16(0.7))]


@pytest.mark.filterwarnings("ignore:class .* is unattainable:UserWarning")
@pytest.mark.parametrize("score", ["kl", "lac", "occupied"])
def test_hcp_in_memory_over_several_internal_blocks_equals_streaming(score):
    # 40,000 rows: the in-memory fit scores three 16,384-row blocks, the stream 9 uneven chunks;
    # gate misses counted in every block, not only the first, make them agree.
    p, y = make_rows(40_000, 6, seed=77, rare=[4, 5], empty_share=0.8, dtype=np.float32)
    make = lambda: HierarchicalConformalClassifier(  # noqa: E731
        alpha=0.2, rare_classes=[4, 5], occupied_alpha=0.1, geometric_score=score)
    memory = make().fit(p, y)
    bounds = [0, 1_000, 9_000, 16_384, 16_390, 25_000, 32_768, 33_000, 39_999, 40_000]
    chunks = [(p[a:b], y[a:b]) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    streamed = fit_streaming(make(), chunks)
    for name in FITTED:
        if hasattr(memory, name):
            a, b = np.asarray(getattr(memory, name)), np.asarray(getattr(streamed, name))
            assert a.tobytes() == b.tobytes(), name
    total = memory.occupied_hits_ + memory.occupied_misses_
    np.testing.assert_array_equal(total[1:], np.bincount(y, minlength=6)[1:])
    assert memory.occupied_misses_[1:4].sum() > 0  # the gate misses rows in every block
    np.testing.assert_array_equal(streamed.predict_set(p), memory.predict_set(p))


class ChunksChangingAfterPass:
    """Re-iterable chunks that ``change(chunks)`` alters once, after the first full pass."""

    checks_repeat_reads = False

    def __init__(self, chunks, change):
        self.chunks, self.change, self.passes = list(chunks), change, 0

    def __iter__(self):
        self.passes += 1
        if self.passes == 2:
            self.chunks = self.change(list(self.chunks))
        yield from self.chunks


def _nan_in_chunk_3(chunks):
    p, y = chunks[3]
    p = p.copy()
    p[0, 0] = np.nan
    return chunks[:3] + [(p, y)] + chunks[4:]


def _chunk_2_shrinks(chunks):
    p, y = chunks[2]
    return chunks[:2] + [(p[:-5], y[:-5])] + chunks[3:]


def _chunk_1_relabelled(chunks):
    p, y = chunks[1]
    return chunks[:1] + [(p, np.roll(y, 1))] + chunks[2:]


@pytest.mark.parametrize("dtype", [np.float16, np.float32])
@pytest.mark.parametrize("change, message", [
    (_nan_in_chunk_3, r"^chunk 3: changed between passes"),
    (_chunk_2_shrinks, r"^chunk 2: changed between passes"),
    (_chunk_1_relabelled, r"^chunk 1: changed between passes"),
    (lambda chunks: chunks[:-1], r"^chunks: pass 2 of the calibration read 6 chunks, pass 1 "
                                 r"read 7"),
])
def test_fit_streaming_refuses_chunks_that_change_between_passes(dtype, change, message):
    p, y = make_rows(3000, 6, seed=4, rare=[4, 5], empty_share=0.8, dtype=dtype)
    chunks = uneven_chunks(p, y, 3)
    fit_streaming(MODELS[3](), ChunksChangingAfterPass(chunks, lambda c: c))  # unchanged: fits
    with pytest.raises(ValueError, match=message):
        fit_streaming(MODELS[3](), ChunksChangingAfterPass(chunks, change))


def test_rows_that_vanish_between_passes_are_refused_before_the_selection():
    # Chunks that claim to fingerprint their own reads but do not: the radix passes still find
    # fewer rows in the chosen bucket than the pass before counted, and say so (numpy's
    # "kth out of bounds" otherwise, or a threshold from two datasets).
    p, y = make_rows(4000, 6, seed=9, rare=[4, 5], empty_share=0.5, dtype=np.float32)
    chunks = uneven_chunks(p, y, 1)

    class Unchecked(ChunksChangingAfterPass):
        checks_repeat_reads = True

    for max_candidates in (1, 4_000_000):  # radix histogram passes, then a collect pass
        shrinking = Unchecked(chunks, lambda c: [(q[: len(q) // 2], z[: len(z) // 2])
                                                 for q, z in c])
        with pytest.raises(ValueError, match=r"^chunks: the data changed between passes of "
                                             r"the calibration: group \d+ has \d+ rows where "
                                             r"the previous pass counted \d+"):
            fit_streaming(SplitConformalClassifier(alpha=0.1), shrinking,
                          max_candidates=max_candidates)


def test_fingerprint_tells_a_shifted_or_edited_large_array_from_a_re_read():
    from hcp.streaming import fingerprint

    volume = np.random.default_rng(2).random((20, 64, 64, 32)).astype(np.float16)  # 5 MiB
    assert fingerprint(volume, None) == fingerprint(volume.copy(), None)
    edited = volume.copy()
    edited[7, 1, 2, 3] = np.nan
    labels = np.random.default_rng(3).integers(0, 20, (64, 64, 32)).astype(np.uint8)
    for other in (np.roll(volume, 1, axis=3), edited, volume[:, :-1]):
        assert fingerprint(other) != fingerprint(volume)
    assert fingerprint(np.roll(labels, 1)) != fingerprint(labels)


def test_label_restrictable_chunks_serve_the_unchecked_passes_of_a_stage_that_reads_few():
    """The LabelRestrictable protocol: HCP's geometric stage reads the rare classes' rows only,
    so its later passes iterate chunks.restrict_labels(mask); the model is the same."""
    from hcp.streaming import LabelRestrictable

    class Restrictable(list):
        masks: list = []

        def restrict_labels(self, mask):
            Restrictable.masks.append(np.asarray(mask).copy())
            return [(p[mask[y]], y[mask[y]]) for p, y in self]

    rng = np.random.default_rng(17)
    y = rng.choice(4, size=6000, p=[0.7, 0.2, 0.06, 0.04])
    P = rng.dirichlet(np.ones(4), size=6000) * 0.5
    P[np.arange(6000), y] += 0.5
    chunks = Restrictable([(P[i:i + 1500], y[i:i + 1500]) for i in range(0, 6000, 1500)])
    assert isinstance(chunks, LabelRestrictable) and not isinstance([], LabelRestrictable)
    make = lambda: HierarchicalConformalClassifier(alpha=0.1, rare_classes=[3],  # noqa: E731
                                                   occupied_alpha=0.1)
    streamed = fit_streaming(make(), chunks, max_candidates=50)
    assert streamed.to_json() == make().fit(P, y).to_json()
    assert Restrictable.masks and all(mask.shape == (4,) for mask in Restrictable.masks)


def test_portable_fingerprint_of_a_memory_map_is_the_file_not_its_path(tmp_path):
    # What fit_dask's workers send: another process, maybe on another machine, compares it,
    # so a memory map's path and inode are left out and its bytes are not read.
    import os

    from hcp.streaming import fingerprint

    volume = np.random.default_rng(5).random((3, 8, 8, 4)).astype(np.float16)
    path, other_name = tmp_path / "scan.npy", tmp_path / "same_file.npy"
    np.save(path, volume)
    os.link(path, other_name)  # the same file under another path (as another mount shows it)
    mapped = np.load(path, mmap_mode="r")
    elsewhere = np.load(other_name, mmap_mode="r")
    assert fingerprint(mapped, portable=True) == fingerprint(elsewhere, portable=True)
    assert fingerprint(mapped) != fingerprint(elsewhere)  # one process: path and inode count
    assert fingerprint(mapped, portable=True) != fingerprint(np.asarray(mapped), portable=True)
    # views of one mapping at other places (same shape and strides) differ
    assert fingerprint(mapped[1:], portable=True) != fingerprint(mapped[:-1], portable=True)
    assert fingerprint(mapped[::-1], portable=True) != fingerprint(mapped, portable=True)
    # rewritten in place, same size, its modification time put back: the status-change time
    # (set by the kernel on every write and touch) tells it
    before = fingerprint(mapped, portable=True)
    info = os.stat(path)
    with open(path, "r+b") as file:
        file.seek(-2, os.SEEK_END)
        file.write(b"\x00\x7e")  # a NaN in the last voxel
    for _ in range(1000):  # until the kernel's coarse clock has ticked
        os.utime(path, ns=(info.st_atime_ns, info.st_mtime_ns))
        if os.stat(path).st_ctime_ns != info.st_ctime_ns:
            break
        time.sleep(0.001)
    rewritten = np.load(path, mmap_mode="r")
    assert os.stat(path).st_mtime_ns == info.st_mtime_ns
    assert fingerprint(rewritten, portable=True) != before
    # arrays that are not memory maps: the bytes, as without portable
    labels = np.arange(40, dtype=np.uint8)
    assert fingerprint(labels, None, portable=True) == fingerprint(labels, None)
