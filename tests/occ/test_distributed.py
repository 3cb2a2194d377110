"""fit_dask: bit-identical thresholds on a real 2-process LocalCluster, clear worker errors."""

from __future__ import annotations

import concurrent.futures
import os
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rowdata import make_rows

dask = pytest.importorskip("dask")
da = pytest.importorskip("dask.array")
distributed = pytest.importorskip("distributed")

from hcp import (  # noqa: E402
    ClassConditionalConformalClassifier,
    HierarchicalConformalClassifier,
    SplitConformalClassifier,
)
from hcp.alpha import argmax_error_counts  # noqa: E402
from hcp.occ import fit_stream  # noqa: E402
from hcp.occ.distributed import (  # noqa: E402
    dask_argmax_error_counts,
    fit_dask,
    folder_arrays,
    local_cluster,
    scan_arrays,
)

MODELS = {
    "scp": lambda: SplitConformalClassifier(alpha=0.1),
    "scp-aps": lambda: SplitConformalClassifier(alpha=0.2, score="aps"),
    "cccp": lambda: ClassConditionalConformalClassifier(alpha=np.linspace(0.05, 0.3, 6)),
    "hcp-kl": lambda: HierarchicalConformalClassifier(alpha=0.15, rare_classes=[4, 5],
                                                      occupied_alpha=0.1),
    "hcp-lac": lambda: HierarchicalConformalClassifier(alpha=0.15, rare_classes=[5],
                                                       occupied_alpha=0.05,
                                                       geometric_score="lac"),
    # a loose gate: the common classes fall back to CCCP, selected in the same passes
    "hcp-fallback": lambda: HierarchicalConformalClassifier(alpha=0.15, rare_classes=[4, 5],
                                                            occupied_alpha=0.2),
    "hcp-paper": lambda: HierarchicalConformalClassifier(alpha=0.15, rare_classes=[4, 5],
                                                         occupied_alpha=0.1, rule="paper",
                                                         unattainable="keep"),
}
# A fit through a worker must not hang a test run: every distributed call gets a deadline.
DEADLINE_S = 120


@pytest.fixture(scope="module")
def client():
    cluster = local_cluster(2)  # 2 single-threaded worker processes
    connected = distributed.Client(cluster, set_as_default=False)
    yield connected
    connected.close()
    cluster.close()


def with_deadline(function, *args, **kwargs):
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        return pool.submit(function, *args, **kwargs).result(timeout=DEADLINE_S)


def uneven_blocks(n: int, seed: int) -> tuple[int, ...]:
    cuts = np.sort(np.random.default_rng(seed).choice(np.arange(1, n), 5, replace=False))
    return tuple(np.diff(np.r_[0, cuts, n]).tolist())


def fitted_json(model) -> str:
    return model.to_json()


@pytest.mark.filterwarnings("ignore:class .* is unattainable:UserWarning")
@pytest.mark.parametrize("name", list(MODELS))
@pytest.mark.parametrize("dtype", [np.float16, np.float32])
def test_cluster_fit_equals_in_memory_bit_for_bit(client, name, dtype):
    p, y = make_rows(6000, 6, seed=31, rare=[4, 5], empty_share=0.8, dtype=dtype)
    # Sorted labels: the first blocks hold only class 0, so most blocks miss some class.
    order = np.argsort(y, kind="stable")
    p, y = p[order], y[order]
    blocks = uneven_blocks(len(y), seed=5)
    probs = da.from_array(p, chunks=(blocks, 6))
    labels = da.from_array(y, chunks=(blocks,))
    for max_candidates in (1, 4_000_000):  # 1: every digit pass runs on the cluster
        ours = with_deadline(fit_dask, MODELS[name](), probs, labels, client=client,
                             max_candidates=max_candidates)
        reference = MODELS[name]().fit(p, y)
        assert fitted_json(ours) == fitted_json(reference)
        assert np.array_equal(ours.predict_set(p), reference.predict_set(p))


def test_valid_mask_and_scheduler_address(client):
    p, y = make_rows(4000, 6, seed=32, rare=[5], empty_share=0.7, dtype=np.float32)
    valid = np.random.default_rng(0).random(4000) < 0.6
    y_stored = np.where(valid, y, 255)  # invalid rows hold a label no class has
    model = with_deadline(
        fit_dask, ClassConditionalConformalClassifier(alpha=0.1),
        da.from_array(p, chunks=(900, 6)), da.from_array(y_stored, chunks=1100),
        da.from_array(valid, chunks=700), client=client.scheduler.address,
    )
    reference = ClassConditionalConformalClassifier(alpha=0.1).fit(p[valid], y[valid])
    assert fitted_json(model) == fitted_json(reference)
    assert model.n_calibration_ == int(valid.sum())


def test_unknown_chunk_sizes_and_class_axis_chunks():
    p, y = make_rows(3000, 6, seed=33, dtype=np.float32)
    keep = np.random.default_rng(1).random(3000) < 0.5
    probs = da.from_array(p, chunks=(700, 3))[da.from_array(keep, chunks=700)]
    labels = da.from_array(y, chunks=700)[da.from_array(keep, chunks=700)]
    assert np.isnan(probs.shape[0])
    model = fit_dask(SplitConformalClassifier(alpha=0.1), probs, labels)
    assert fitted_json(model) == fitted_json(SplitConformalClassifier(alpha=0.1).fit(
        p[keep], y[keep]))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.integers(20, 400), block=st.integers(1, 150), seed=st.integers(0, 10_000),
       alpha=st.sampled_from([0.05, 0.1, 0.3]))
def test_any_chunking_gives_the_in_memory_thresholds(n, block, seed, alpha):
    p, y = make_rows(n, 4, seed=seed, dtype=np.float16)
    p[: n // 3] = p[0]  # ties across blocks
    y[: n // 3] = y[0]
    model = fit_dask(ClassConditionalConformalClassifier(alpha=alpha),
                     da.from_array(p, chunks=(block, 4)), da.from_array(y, chunks=block),
                     max_candidates=3)
    reference = ClassConditionalConformalClassifier(alpha=alpha).fit(p, y)
    assert fitted_json(model) == fitted_json(reference)


def test_numpy_inputs_are_wrapped():
    p, y = make_rows(500, 4, seed=34)
    model = fit_dask(SplitConformalClassifier(alpha=0.1), p, y)
    assert model.threshold_ == SplitConformalClassifier(alpha=0.1).fit(p, y).threshold_


# -- worker-side errors -------------------------------------------------------------------
def test_worker_error_names_block_and_row(client):
    p, y = make_rows(3000, 6, seed=35, dtype=np.float32)
    p[2345, 1] = np.nan
    with pytest.raises(ValueError, match=r"block 3, rows 2100\.\.2799.*non-finite.*row 2345"):
        with_deadline(fit_dask, SplitConformalClassifier(alpha=0.1),
                      da.from_array(p, chunks=(700, 6)), da.from_array(y, chunks=700),
                      client=client)


def test_worker_label_error_surfaces(client):
    p, y = make_rows(3000, 6, seed=36, dtype=np.float32)
    y[10] = 6
    with pytest.raises(ValueError, match=r"block 0.*labels.*6"):
        with_deadline(fit_dask, ClassConditionalConformalClassifier(alpha=0.1),
                      da.from_array(p, chunks=(700, 6)), da.from_array(y, chunks=700),
                      client=client)


@pytest.mark.parametrize("as_scans", [True, False])
def test_worker_file_error_surfaces(client, tmp_path, as_scans):
    for name in ("probs", "labels"):
        (tmp_path / name).mkdir()
    for scan in ("000000", "000001"):
        np.save(tmp_path / "probs" / f"{scan}.npy", np.full((2, 2, 2, 1), 0.5))
        np.save(tmp_path / "labels" / f"{scan}.npy", np.zeros((2, 2, 1), dtype=np.uint8))
    arrays = folder_arrays(tmp_path / "probs", tmp_path / "labels")
    (tmp_path / "probs" / "000001.npy").unlink()  # gone before the workers read it
    with pytest.raises(FileNotFoundError, match="000001.npy"):
        with_deadline(fit_dask, SplitConformalClassifier(alpha=0.1),
                      *((arrays,) if as_scans else arrays[:3]), client=client)


class _LoaderOnlyHere:
    """A loader that cannot be unpickled in any other process, like one defined in a module
    the workers cannot import (whether a test module is importable there depends on paths)."""

    def __init__(self):
        self.pid = os.getpid()

    def __getstate__(self):
        return {"pid": self.pid}

    def __setstate__(self, state):
        if os.getpid() != state["pid"]:
            raise ModuleNotFoundError("No module named 'only_on_the_client'")
        self.pid = state["pid"]

    def __call__(self, index):
        return np.full((2, 2, 2, 1), 0.5), np.zeros((2, 2, 1), dtype=np.int64)


@pytest.mark.parametrize("as_scans", [True, False])
def test_loader_the_workers_cannot_import_is_an_error_not_a_hang(client, as_scans):
    arrays = scan_arrays(range(2), _LoaderOnlyHere())
    # The message names whichever import failed ('tests.occ' where the test module is not
    # importable on the workers, 'only_on_the_client' where it is).
    with pytest.raises(RuntimeError, match="load: could not be unpickled on a Dask worker "
                                           r"\(No module named '(tests\.occ|only_on_the_client)"):
        with_deadline(fit_dask, SplitConformalClassifier(alpha=0.1),
                      *((arrays,) if as_scans else arrays[:3]), client=client)


# -- bad input raised before any work -------------------------------------------------------
def test_bad_inputs():
    p, y = make_rows(100, 4, seed=37)
    probs, labels = da.from_array(p, chunks=(30, 4)), da.from_array(y, chunks=30)
    with pytest.raises(ValueError, match="probs: expected a \\(n, K\\)"):
        fit_dask(SplitConformalClassifier(alpha=0.1), probs[:, 0], labels)
    with pytest.raises(ValueError, match="labels: 99 rows but probs has 100"):
        fit_dask(SplitConformalClassifier(alpha=0.1), probs, labels[:99])
    with pytest.raises(TypeError, match="valid: must be boolean"):
        fit_dask(SplitConformalClassifier(alpha=0.1), probs, labels, labels)
    with pytest.raises(ValueError, match="labels: expected shape"):
        fit_dask(SplitConformalClassifier(alpha=0.1), probs, probs)
    with pytest.raises(TypeError, match="probs: expected a dask.array"):
        fit_dask(SplitConformalClassifier(alpha=0.1), "rows", labels)
    with pytest.raises(ValueError, match="estimator=None"):
        fit_dask(SplitConformalClassifier(estimator=object(), alpha=0.1), probs, labels)
    with pytest.raises(ValueError, match="max_candidates"):
        fit_dask(SplitConformalClassifier(alpha=0.1), probs, labels, max_candidates=0)
    with pytest.raises(ValueError, match="no rows"):
        fit_dask(SplitConformalClassifier(alpha=0.1), probs[:0], labels[:0])
    finer = da.from_array(y, chunks=20)  # 5 blocks against the 4 of probs
    with pytest.raises(ValueError, match="as many blocks as probs"):
        fit_dask(SplitConformalClassifier(alpha=0.1), probs[probs[:, 0] >= 0],
                 finer[finer >= 0])


# -- scans and folders ----------------------------------------------------------------------
def make_scans(n_scans: int, seed: int, dtype=np.float32):
    rng = np.random.default_rng(seed)
    scans = []
    for _ in range(n_scans):
        probs, labels = make_rows(6 * 5 * 4, 5, seed=int(rng.integers(1 << 30)), rare=[4],
                                  empty_share=0.7, dtype=dtype)
        labels = labels.copy()
        labels[rng.random(labels.size) < 0.1] = 255
        scans.append((probs.T.reshape(5, 6, 5, 4).copy(), labels.reshape(6, 5, 4)))
    return scans


@pytest.mark.filterwarnings("ignore:class .* is unattainable:UserWarning")
def test_folder_of_volumes_matches_fit_stream(client, tmp_path):
    scans = make_scans(4, seed=38, dtype=np.float16)
    (tmp_path / "probs").mkdir()
    (tmp_path / "labels").mkdir()
    for index, (probs, labels) in enumerate(scans):
        np.save(tmp_path / "probs" / f"{index:06d}.npy", probs)
        np.save(tmp_path / "labels" / f"{index:06d}.npy", labels.astype(np.uint8))
    arrays = folder_arrays(tmp_path / "probs", tmp_path / "labels")
    assert arrays.probs.numblocks == (4, 1) and arrays.grid_shape == (6, 5, 4)

    def make():
        return HierarchicalConformalClassifier(alpha=0.2, rare_classes=[4], occupied_alpha=0.1)

    ours = with_deadline(fit_dask, make(), *arrays[:3], client=client)
    assert fitted_json(ours) == fitted_json(fit_stream(make(), scans))


def test_scan_arrays_with_valid_masks_and_logits():
    scans = make_scans(3, seed=39)
    rng = np.random.default_rng(2)
    logit_scans = [(np.log(probs.astype(np.float64)), labels, rng.random(labels.shape) < 0.8)
                   for probs, labels in scans]
    arrays = scan_arrays(range(3), logit_scans.__getitem__, logits=True)
    ours = fit_dask(SplitConformalClassifier(alpha=0.1), *arrays[:3])
    reference = fit_stream(SplitConformalClassifier(alpha=0.1), logit_scans, logits=True)
    assert fitted_json(ours) == fitted_json(reference)


def six_class_scans(n_scans: int, seed: int, dtype, ignored: float = 0.0):
    """Scans of 6 classes (rare 4 and 5, as MODELS' HCPs) on a 6 x 5 x 4 grid."""
    rng = np.random.default_rng(seed)
    scans = []
    for _ in range(n_scans):
        probs, labels = make_rows(6 * 5 * 4, 6, seed=int(rng.integers(1 << 30)), rare=[4, 5],
                                  empty_share=0.7, dtype=dtype)
        labels = labels.copy()
        labels[rng.random(labels.size) < ignored] = 255
        scans.append((probs.T.reshape(6, 6, 5, 4).copy(), labels.reshape(6, 5, 4)))
    return scans


@pytest.mark.filterwarnings("ignore:class .* is unattainable:UserWarning")
@pytest.mark.parametrize("as_scans", [True, False])
# float16 HCP: the gate's pass, then the semantic pass, which also counts the direct rule's
# size check; float32 hcp-kl: a size pass of its own
@pytest.mark.parametrize("name, dtype, reads", [
    ("scp", np.float16, 1), ("cccp", np.float16, 1), ("hcp-kl", np.float16, 2),
    ("hcp-lac", np.float16, 2), ("scp", np.float32, 2), ("hcp-kl", np.float32, 4),
])
def test_passes_read_each_scan_once_or_twice_for_float16(name, dtype, reads, as_scans):
    # The local threaded scheduler: each pass reads each scan once, plus scan_arrays' own
    # read of the first scan for its metadata.
    scans = six_class_scans(4, seed=0, dtype=dtype)
    counted = []

    def load(i):
        counted.append(i)
        return scans[i]

    arrays = scan_arrays(range(4), load)
    ours = fit_dask(MODELS[name](), *((arrays,) if as_scans else arrays[:3]))
    assert len(counted) == 1 + 4 * reads
    assert fitted_json(ours) == fitted_json(fit_stream(MODELS[name](), scans))


# -- scans handed to the workers: fit_stream's pass on each scan -----------------------------
@pytest.mark.filterwarnings("ignore:class .* is unattainable:UserWarning")
@pytest.mark.parametrize("name, dtype", [(name, np.float16) for name in MODELS]
                         + [("scp-aps", np.float32), ("hcp-kl", np.float32)])
def test_cluster_scans_equal_fit_stream_bit_for_bit(client, name, dtype):
    scans = six_class_scans(5, seed=43, dtype=dtype, ignored=0.2)
    arrays = scan_arrays(range(5), scans.__getitem__)
    reference = fit_stream(MODELS[name](), scans)
    for max_candidates in (1, 4_000_000):  # 1: every digit and collect pass on the workers
        ours = with_deadline(fit_dask, MODELS[name](), arrays, client=client,
                             max_candidates=max_candidates)
        assert fitted_json(ours) == fitted_json(reference)
    rows = [(np.asarray(probs).reshape(6, -1).T, labels.ravel()) for probs, labels in scans]
    p = np.concatenate([r for r, _ in rows])
    y = np.concatenate([labels for _, labels in rows])
    assert fitted_json(ours) == fitted_json(MODELS[name]().fit(p[y != 255], y[y != 255]))


def test_cluster_scans_with_valid_masks_and_logits(client):
    scans = six_class_scans(3, seed=44, dtype=np.float32, ignored=0.1)
    rng = np.random.default_rng(4)
    logit_scans = [(np.log(probs.astype(np.float64)), labels, rng.random(labels.shape) < 0.8)
                   for probs, labels in scans]
    arrays = scan_arrays(range(3), logit_scans.__getitem__, logits=True)
    ours = with_deadline(fit_dask, MODELS["hcp-kl"](), arrays, client=client)
    assert fitted_json(ours) == fitted_json(fit_stream(MODELS["hcp-kl"](), logit_scans,
                                                       logits=True))


@pytest.mark.filterwarnings("ignore:class .* is unattainable:UserWarning")
@pytest.mark.parametrize("name", ["scp", "cccp", "hcp-kl"])
def test_workers_keep_float16_scans_as_class_planes_like_fit_stream(monkeypatch, name):
    # The same pass code: a worker gathers a float16 scan's rows exactly when fit_stream
    # does (SCP and CCCP never; HCP only for the rows its stages score).
    from hcp._plane_rows import PlaneRows

    gathered = []
    materialize, take = PlaneRows.materialize, PlaneRows.__getitem__

    def counting_materialize(self):
        gathered.append(("all", self.shape))
        return materialize(self)

    def counting_take(self, rows):
        gathered.append(("some", self.shape, np.count_nonzero(rows) if rows.dtype == bool
                         else len(rows)))
        return take(self, rows)

    monkeypatch.setattr(PlaneRows, "materialize", counting_materialize)
    monkeypatch.setattr(PlaneRows, "__getitem__", counting_take)
    scans = six_class_scans(4, seed=45, dtype=np.float16)
    reference = fit_stream(MODELS[name](), scans)
    streamed, gathered[:] = list(gathered), []
    with dask.config.set(scheduler="sync"):
        ours = fit_dask(MODELS[name](), scan_arrays(range(4), scans.__getitem__))
    assert sorted(gathered) == sorted(streamed)  # the scans' order may differ
    assert (gathered == []) == (name != "hcp-kl")
    assert fitted_json(ours) == fitted_json(reference)


def test_scan_errors_name_the_scan_like_fit_stream(client):
    scans = six_class_scans(4, seed=46, dtype=np.float16)
    scans[2][0][1, 3, 2, 1] = np.nan
    with pytest.raises(ValueError) as streamed:
        fit_stream(SplitConformalClassifier(alpha=0.1), scans)
    assert "chunk 2" in str(streamed.value) and "non-finite" in str(streamed.value)
    with pytest.raises(ValueError) as ours:
        with_deadline(fit_dask, SplitConformalClassifier(alpha=0.1),
                      scan_arrays(range(4), scans.__getitem__), client=client)
    assert str(ours.value) == str(streamed.value)
    scans = six_class_scans(3, seed=47, dtype=np.float16)
    scans[1] = (scans[1][0], np.full((6, 5, 4), 9, dtype=np.uint8))
    with pytest.raises(ValueError, match=r"scan 1: labels: value 9"):
        fit_dask(SplitConformalClassifier(alpha=0.1), scan_arrays(range(3), scans.__getitem__))
    scans[1] = (scans[1][0][:, :5], scans[1][1][:5])
    with pytest.raises(ValueError, match=r"scan 1: probabilities of shape \(6, 5, 5, 4\)"):
        fit_dask(SplitConformalClassifier(alpha=0.1), scan_arrays(range(3), scans.__getitem__))


def test_local_cluster_workers_keep_the_default_allocator(client):
    # Dask's nanny sets MALLOC_TRIM_THRESHOLD_ in its workers; local_cluster's workers lack
    # it, and get the rest of the nanny's environment (one BLAS thread).
    environ = client.run(lambda: (os.environ.get("MALLOC_TRIM_THRESHOLD_"),
                                  os.environ.get("OMP_NUM_THREADS")))
    assert len(environ) == 2 and set(environ.values()) == {(None, "1")}
    assert dask.config.get("distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_") \
        is not None  # the setting was changed for the cluster's start only


@pytest.mark.filterwarnings("ignore:class .* is unattainable:UserWarning")
def test_tasks_of_several_scans_number_the_scans_globally(client, monkeypatch):
    from hcp.occ import _dask_passes

    assert _dask_passes.scans_per_task(100, {"scheduler": client}) == 100 // (4 * 2)
    assert _dask_passes.scans_per_task(3, {"scheduler": client}) == 1
    monkeypatch.setattr(_dask_passes, "TASKS_PER_THREAD", 1)
    assert _dask_passes.scans_per_task(7, {"scheduler": client}) == 3  # tasks 0-2, 3-5, 6
    scans = six_class_scans(7, seed=49, dtype=np.float16)
    arrays = scan_arrays(range(7), scans.__getitem__)
    ours = with_deadline(fit_dask, MODELS["hcp-kl"](), arrays, client=client)
    assert fitted_json(ours) == fitted_json(fit_stream(MODELS["hcp-kl"](), scans))
    scans[4][0][2, 1, 1, 1] = np.inf
    with pytest.raises(ValueError, match="chunk 4 probabilities"):
        with_deadline(fit_dask, MODELS["scp"](), arrays, client=client)
    with pytest.raises(ValueError, match="chunk 4 probabilities"):  # grouped: the same
        with_deadline(fit_dask, MODELS["cccp"](), arrays, client=client,
                      groups=np.zeros((6, 5, 4), dtype=int))


def test_scans_take_no_labels_and_rows_need_them():
    scans = six_class_scans(2, seed=48, dtype=np.float32)
    arrays = scan_arrays(range(2), scans.__getitem__)
    with pytest.raises(TypeError, match="labels, valid: scans from scan_arrays"):
        fit_dask(SplitConformalClassifier(alpha=0.1), arrays, arrays.labels)
    with pytest.raises(TypeError, match="labels, valid: scans from scan_arrays"):
        dask_argmax_error_counts(arrays, valid=arrays.labels >= 0)
    with pytest.raises(TypeError, match="labels: required with probability rows"):
        fit_dask(SplitConformalClassifier(alpha=0.1), arrays.probs)
    with pytest.raises(TypeError, match="labels: required with probability rows"):
        dask_argmax_error_counts(arrays.probs)
    p = np.concatenate([probs.reshape(6, -1).T for probs, _ in scans])
    y = np.concatenate([labels.ravel() for _, labels in scans])
    expected = argmax_error_counts(p, y)
    support, errors = dask_argmax_error_counts(arrays)
    assert support.tolist() == expected[0].tolist() and errors.tolist() == expected[1].tolist()


def test_scan_arrays_rejects_mismatched_scans():
    scans = make_scans(2, seed=40)
    scans[1] = (scans[1][0][:, :5], scans[1][1][:5])
    arrays = scan_arrays(range(2), scans.__getitem__)
    with pytest.raises(ValueError, match=r"scan 1: probabilities of shape \(5, 5, 5, 4\)"):
        fit_dask(SplitConformalClassifier(alpha=0.1), *arrays[:3])
    with pytest.raises(ValueError, match="items: no scans"):
        scan_arrays([], scans.__getitem__)


def test_dask_argmax_error_counts_match_in_memory():
    p, y = make_rows(2500, 6, seed=41, dtype=np.float32)
    valid = np.random.default_rng(3).random(2500) < 0.7
    support, errors = dask_argmax_error_counts(
        da.from_array(p, chunks=(600, 6)), da.from_array(np.where(valid, y, 255), chunks=600),
        da.from_array(valid, chunks=600))
    expected = argmax_error_counts(p[valid], y[valid])
    assert support.tolist() == expected[0].tolist() and errors.tolist() == expected[1].tolist()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ValueError, match="labels"):
            dask_argmax_error_counts(da.from_array(p, chunks=(600, 6)),
                                     da.from_array(np.where(valid, y, 255), chunks=600))


class _FakeClient:
    """Stands in for a distributed.Client whose workers report an hcp version (or none)."""

    def __init__(self, version):
        self.version = version
        self.asked = []

    def run(self, function, *args):
        import importlib.metadata

        self.asked.append((function, args))
        if self.version is None:
            raise importlib.metadata.PackageNotFoundError("hcp")
        return {"tcp://worker:1": self.version}


def test_workers_without_this_hcp_are_refused_before_any_work():
    p, y = make_rows(100, 4, seed=42)
    with pytest.raises(RuntimeError, match="hcp is not installed on the Dask workers"):
        fit_dask(SplitConformalClassifier(alpha=0.1), p, y, client=_FakeClient(None))
    with pytest.raises(RuntimeError, match=r"other hcp versions .*tcp://worker:1.*0\.0\.0rc9"):
        fit_dask(SplitConformalClassifier(alpha=0.1), p, y, client=_FakeClient("0.0.0rc9"))


def test_workers_are_asked_for_this_distribution():
    # "hcp" is another PyPI project's distribution; ours is hcp-conformal.
    import importlib.metadata

    import hcp
    from hcp.occ._dask_passes import check_workers

    client = _FakeClient(hcp.__version__)
    check_workers(client)  # same version: accepted
    assert client.asked == [(importlib.metadata.version, ("hcp-conformal",))]


@pytest.mark.filterwarnings("ignore:.*too few calibration rows:UserWarning")
@pytest.mark.filterwarnings("ignore:HierarchicalConformalClassifier. class:UserWarning")
@pytest.mark.parametrize("name, dtype", [("scp", np.float16), ("cccp", np.float16),
                                         ("cccp", np.float32), ("hcp-kl", np.float16),
                                         ("hcp-lac", np.float32)])
def test_cluster_scans_with_groups_equal_fit_stream(client, name, dtype):
    scans = six_class_scans(5, seed=45, dtype=dtype, ignored=0.2)
    bands = np.random.default_rng(5).integers(0, 3, size=(6, 5, 4)) * 10
    arrays = scan_arrays(range(5), scans.__getitem__)
    reference = fit_stream(MODELS[name](), scans, groups=bands)
    for max_candidates in (1, 4_000_000):
        ours = with_deadline(fit_dask, MODELS[name](), arrays, client=client, groups=bands,
                             max_candidates=max_candidates)
        assert fitted_json(ours) == fitted_json(reference)
    np.testing.assert_array_equal(ours.group_values_, [0, 10, 20])
    with pytest.raises(ValueError, match=r"groups: with scans, expected an \(X, Y, Z\) grid "
                                         r"of shape \(6, 5, 4\)"):
        fit_dask(MODELS[name](), arrays, groups=bands.reshape(-1))


def test_scans_that_change_between_passes_are_refused():
    # float32 SCP reads each scan twice; scan 2 (of 4) reads other data the second time. Each
    # pass's tasks may run anywhere, so the driver compares the workers' fingerprints.
    scans = six_class_scans(4, seed=46, dtype=np.float32)
    reads = {i: 0 for i in range(4)}

    def load(i):
        reads[i] += 1
        probs, labels = scans[i]
        if i == 2 and reads[i] == 2:
            probs = probs[::-1].copy()
        return probs, labels

    arrays = scan_arrays(range(4), load)  # reads scan 0 for its metadata
    with dask.config.set(scheduler="synchronous"):
        with pytest.raises(ValueError, match="scan 2: changed between passes of the "
                                             "calibration"):
            fit_dask(SplitConformalClassifier(alpha=0.1), arrays)
        assert reads == {0: 3, 1: 2, 2: 2, 3: 2}
        # the same scans, unchanged, fit (each worker task's own log sees one pass only)
        reads[2] = 5
        model = fit_dask(SplitConformalClassifier(alpha=0.1), arrays)
    assert fitted_json(model) == fitted_json(fit_stream(SplitConformalClassifier(alpha=0.1),
                                                        scans))


# -- the data flow of a pass: what runs where, and what travels --------------------------------
def _task_names(stream) -> list[str]:
    return [task["key"][0] if isinstance(task["key"], tuple) else task["key"]
            for task in stream.data]


@pytest.mark.filterwarnings("ignore:class .* is unattainable:UserWarning")
def test_partials_are_merged_on_the_driver_unless_there_are_many(client, monkeypatch):
    from hcp.occ import _dask_passes

    scans = six_class_scans(7, seed=50, dtype=np.float16)
    arrays = scan_arrays(range(7), scans.__getitem__)
    monkeypatch.setattr(_dask_passes, "TASKS_PER_THREAD", 100)  # one scan a task: 7 tasks
    with distributed.get_task_stream(client=client) as stream:
        ours = with_deadline(fit_dask, MODELS["cccp"](), arrays, client=client)
    names = _task_names(stream)
    # one pass, each task reads one scan and ships its partial to the driver; the stage and
    # the loader travel inside the tasks
    assert len(names) == 7 and all(name.startswith("_scan_partial") for name in names)
    assert fitted_json(ours) == fitted_json(fit_stream(MODELS["cccp"](), scans))
    # more partials than the driver takes: a tree of merge tasks (fan-in 3) on the workers
    # first, 7 -> 3 -> 1 partials, for every kind of pass
    monkeypatch.setattr(_dask_passes, "DRIVER_PARTIALS", 2)
    monkeypatch.setattr(_dask_passes, "FAN_IN", 3)
    for name, dtype, max_candidates in (("hcp-kl", np.float16, 4_000_000),
                                        ("scp", np.float32, 1)):  # candidates, digit passes
        scans = six_class_scans(7, seed=51, dtype=dtype, ignored=0.2)
        arrays = scan_arrays(range(7), scans.__getitem__)
        with distributed.get_task_stream(client=client) as stream:
            ours = with_deadline(fit_dask, MODELS[name](), arrays, client=client,
                                 max_candidates=max_candidates)
        names = _task_names(stream)
        n_passes = sum(name.startswith("_scan_partial") for name in names) // 7
        assert sum(name.startswith("_merge_many") for name in names) == 4 * n_passes
        assert fitted_json(ours) == fitted_json(fit_stream(MODELS[name](), scans))
    # row blocks: the same (9 blocks -> 3 -> 1)
    p = np.concatenate([probs.reshape(6, -1).T for probs, _ in scans])
    y = np.concatenate([labels.ravel() for _, labels in scans])
    rows = with_deadline(fit_dask, MODELS["scp"](), da.from_array(p, chunks=(100, 6)),
                         da.from_array(y, chunks=100), da.from_array(y != 255, chunks=100),
                         client=client, max_candidates=1)
    assert fitted_json(rows) == fitted_json(MODELS["scp"]().fit(p[y != 255], y[y != 255]))


@pytest.mark.filterwarnings("ignore:class .* is unattainable:UserWarning")
def test_a_large_stage_travels_once_per_pass(client, monkeypatch):
    from hcp.occ import _dask_passes

    scans = six_class_scans(4, seed=52, dtype=np.float16)
    arrays = scan_arrays(range(4), scans.__getitem__)
    monkeypatch.setattr(_dask_passes, "INLINE_BYTES", 0)  # every stage and loader is large
    with distributed.get_task_stream(client=client) as stream:
        ours = with_deadline(fit_dask, MODELS["hcp-kl"](), arrays, client=client)
    names = _task_names(stream)
    n_passes = sum(name.startswith("_scan_partial") for name in names) // 4
    assert n_passes == 2  # float16 HCP: the geometric level, then the semantic level
    # one task per pass for the stage and one for the scans' loader, each computed once
    assert sum(name.startswith("PassTask") for name in names) == n_passes
    assert sum(name.startswith("ScanSource") for name in names) == n_passes
    assert fitted_json(ours) == fitted_json(fit_stream(MODELS["hcp-kl"](), scans))


def test_shipped_partials_round_trip_exactly_and_stay_untouched():
    from hcp.occ._dask_passes import _add_partial, _merge_many, _sparse

    rng = np.random.default_rng(53)
    dense = [rng.integers(0, 3, 4 * 65536) * (rng.random(4 * 65536) < 0.01) for _ in range(5)]
    dense[3][7] = 1 << 40  # a count beyond int32 keeps int64
    partials = [_sparse({"rows": int(h.sum()), "counts": h.reshape(4, -1).sum(axis=1),
                         "codes": h.copy(), "histogram": None, "scan_prints": [(i, (i,))]})
                for i, h in enumerate(dense)]
    assert partials[0]["codes"][1].dtype == np.int32 and partials[0]["codes"][2].dtype == np.int32
    assert partials[3]["codes"][2].dtype == np.int64
    kept = [{key: (value[1].copy(), value[2].copy()) if key == "codes" else
             (value.copy() if isinstance(value, np.ndarray) else value)
             for key, value in p.items()} for p in partials]
    merged = None
    for partial in partials[::-1]:  # any order
        merged = _add_partial(merged, partial)
    total = np.sum(dense, axis=0)
    np.testing.assert_array_equal(merged["codes"], total)
    assert merged["codes"].dtype == np.int64 and merged["histogram"] is None
    np.testing.assert_array_equal(merged["counts"], total.reshape(4, -1).sum(axis=1))
    assert merged["rows"] == int(total.sum())
    assert sorted(merged["scan_prints"]) == [(i, (i,)) for i in range(5)]
    tree = _add_partial(None, _merge_many([_merge_many(partials[:2]), _merge_many(partials[2:])]))
    np.testing.assert_array_equal(tree["codes"], total)
    for partial, before in zip(partials, kept, strict=True):  # inputs untouched
        np.testing.assert_array_equal(partial["codes"][1], before["codes"][0])
        np.testing.assert_array_equal(partial["codes"][2], before["codes"][1])
        np.testing.assert_array_equal(partial["counts"], before["counts"])


class _FakeCluster:
    """Stands in for a distributed.Client: the scheduler's list of workers (each with its
    scratch directory) and the workers' answers to ``run``."""

    def __init__(self, workers: dict, versions: dict):
        self.workers, self.versions, self.asked = workers, versions, []

    def scheduler_info(self):
        return {"workers": {address: {"local_directory": directory, "nthreads": 1}
                            for address, directory in self.workers.items()}}

    def run(self, function, *args, workers=None):
        asked = sorted(self.workers if workers is None else workers)
        self.asked.append(asked)
        return {address: self.versions.get(address, function(*args)) for address in asked}


def test_each_worker_process_is_checked_once(monkeypatch):
    from hcp.occ import _dask_passes

    monkeypatch.setattr(_dask_passes, "_CHECKED_WORKERS", set())
    cluster = _FakeCluster({"tcp://a:1": "/scratch/worker-a", "tcp://b:1": "/scratch/worker-b"},
                           {})
    _dask_passes.check_workers(cluster)
    _dask_passes.check_workers(cluster)  # the same processes: nothing asked
    assert cluster.asked == [["tcp://a:1", "tcp://b:1"]]
    cluster.workers["tcp://c:1"] = "/scratch/worker-c"  # a worker joins: only it is asked
    cluster.workers["tcp://a:1"] = "/scratch/worker-a2"  # restarted at the same address
    _dask_passes.check_workers(cluster)
    assert cluster.asked[1:] == [["tcp://a:1", "tcp://c:1"]]
    cluster.workers["tcp://d:1"] = "/scratch/worker-d"
    cluster.versions["tcp://d:1"] = "0.0.0rc9"
    for _ in range(2):  # refused, and asked again next time (a refusal is not remembered)
        with pytest.raises(RuntimeError, match=r"other hcp versions .*tcp://d:1.*0\.0\.0rc9"):
            _dask_passes.check_workers(cluster)
    assert cluster.asked[2:] == [["tcp://d:1"], ["tcp://d:1"]]


def test_workers_without_a_local_directory_are_asked_every_time(monkeypatch):
    # Without every worker's local directory a restarted process cannot be told from the one
    # checked before at its address: every worker is asked on every call, none remembered.
    from hcp.occ import _dask_passes

    monkeypatch.setattr(_dask_passes, "_CHECKED_WORKERS", set())
    cluster = _FakeCluster({"tcp://a:1": "/scratch/worker-a", "tcp://b:1": None}, {})
    _dask_passes.check_workers(cluster)
    _dask_passes.check_workers(cluster)
    assert cluster.asked == [["tcp://a:1", "tcp://b:1"]] * 2
    assert not _dask_passes._CHECKED_WORKERS
    cluster.versions["tcp://b:1"] = "0.0.0rc9"  # b restarted with another hcp: refused
    with pytest.raises(RuntimeError, match=r"other hcp versions .*tcp://b:1.*0\.0\.0rc9"):
        _dask_passes.check_workers(cluster)


def test_a_memory_mapped_scan_rewritten_between_passes_is_refused(client, tmp_path,
                                                                   monkeypatch):
    # The workers fingerprint a memory-mapped scan by its file's size and times, not its
    # bytes (another worker, maybe on another machine, reads the next pass).
    import os

    from hcp.occ import _dask_passes
    from hcp.occ.datasets import write_probabilities

    scans = six_class_scans(3, seed=54, dtype=np.float32)  # SCP on float32: two passes
    for folder in ("probs", "labels"):
        (tmp_path / folder).mkdir()
    for index, (probs, labels) in enumerate(scans):
        np.save(tmp_path / "probs" / f"{index:06d}.npy", probs)
        np.save(tmp_path / "labels" / f"{index:06d}.npy", labels.astype(np.uint8))
        os.utime(tmp_path / "probs" / f"{index:06d}.npy", ns=(10**18, 10**18))  # written long ago
    arrays = folder_arrays(tmp_path / "probs", tmp_path / "labels")
    unchanged = with_deadline(fit_dask, SplitConformalClassifier(alpha=0.1), arrays,
                              client=client)
    assert fitted_json(unchanged) == fitted_json(fit_stream(SplitConformalClassifier(alpha=0.1),
                                                            scans))
    first_pass = _dask_passes.ScanPasses.__call__
    passes = []

    def rewrite_after_the_first_pass(self, task):
        result = first_pass(self, task)
        passes.append(task.kind)
        if len(passes) == 1:
            write_probabilities(tmp_path / "probs" / "000001.npy", scans[1][0][::-1].copy())
        return result

    monkeypatch.setattr(_dask_passes.ScanPasses, "__call__", rewrite_after_the_first_pass)
    with pytest.raises(ValueError, match=r"^scan 1: changed between passes of the calibration"):
        with_deadline(fit_dask, SplitConformalClassifier(alpha=0.1), arrays, client=client)
    assert len(passes) == 1
