"""The demo's scene cache, the families' d̂ drawn from one rendering, the iid floor of CovGap,
the split runner and the summary's schema."""

import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from hcp.demo import quick_config
from hcp.demo.data import depth_error_model
from hcp.demo.evaluation import SceneRows, iid_covgap_floor, split_scenes
from hcp.demo.scenes import cache_key, family_frames, load_scenes
from hcp.demo.splits import SplitRunner
from hcp.occ.synthetic import make_frame

SEEDS = [1000001, 1000003]
GRID = (0.8, 16.0)  # voxel size and camera downscale: small scenes


# -- the families' frames from one rendering --------------------------------------------------
@pytest.mark.parametrize("scale", [1.0, 12.0])
def test_family_frames_equal_make_frame_with_that_error_model(scale):
    scenes = load_scenes(SEEDS, *GRID, cache=False)
    frames = family_frames(scenes, scale)
    for position, seed in enumerate(SEEDS):
        frame = make_frame(seed, voxel_size=GRID[0], downscale=GRID[1],
                           error_model=depth_error_model(scale))
        assert np.array_equal(frames.depth_hat[position].numpy(), frame.depth_hat)
        assert np.array_equal(frames.sigma_true[position].numpy(), frame.sigma_true)
        assert np.array_equal(frames.images[position].numpy(), frame.image)
        assert np.array_equal(frames.labels[position], frame.labels_eval)
        assert np.array_equal(frames.visible[position], frame.camera_seen)
        assert np.array_equal(frames.depth[position].numpy(), frame.depth.astype(np.float32))


def test_the_families_differ_only_in_depth_hat():
    scenes = load_scenes(SEEDS[:1], *GRID, cache=False)
    stereo, mono = family_frames(scenes, 1.0), family_frames(scenes, 12.0)
    assert np.array_equal(stereo.images.numpy(), mono.images.numpy())
    assert np.array_equal(stereo.labels, mono.labels)
    hit = np.isfinite(stereo.depth.numpy())
    error = [np.abs(f.depth_hat.numpy() - f.depth.numpy())[hit].mean()
             for f in (stereo, mono)]
    assert error[1] > 1.5 * error[0]  # a much worse depth model (other error terms unscaled)


# -- the cache ----------------------------------------------------------------------------------
def _files(folder: Path) -> list[Path]:
    return sorted(folder.rglob("*.npz"))


def test_cache_round_trip_gives_the_rendered_arrays(tmp_path):
    rendered = load_scenes(SEEDS, *GRID, cache=False)
    first = load_scenes(SEEDS, *GRID, cache_dir=tmp_path)
    again = load_scenes(SEEDS[::-1], *GRID, cache_dir=tmp_path)
    assert (first.cached, again.cached) == (0, 2)
    assert [p.name for p in _files(tmp_path)] == [f"{s}.npz" for s in SEEDS]
    assert _files(tmp_path)[0].parent.name == cache_key(*GRID)
    for name in ("images", "depth", "semantic", "labels", "visible"):
        assert np.array_equal(getattr(first, name), getattr(rendered, name)), name
        assert np.array_equal(getattr(again, name)[::-1], getattr(rendered, name)), name
    assert not list(tmp_path.rglob("*.tmp"))


def test_a_corrupt_cache_file_is_rendered_again(tmp_path):
    reference = load_scenes(SEEDS, *GRID, cache_dir=tmp_path)
    damaged = _files(tmp_path)[0]
    damaged.write_bytes(damaged.read_bytes()[:100])  # a truncated zip
    again = load_scenes(SEEDS, *GRID, cache_dir=tmp_path)
    assert again.cached == 1
    assert np.array_equal(again.labels, reference.labels)
    assert load_scenes(SEEDS, *GRID, cache_dir=tmp_path).cached == 2  # rewritten, readable
    damaged.write_bytes(b"not a zip file at all")
    assert load_scenes(SEEDS, *GRID, cache_dir=tmp_path).cached == 1


def test_a_cache_file_of_another_key_or_seed_is_not_trusted(tmp_path):
    load_scenes(SEEDS, *GRID, cache_dir=tmp_path)
    first, second = _files(tmp_path)
    # another scene's file under this scene's name: the stored seed differs
    first.write_bytes(second.read_bytes())
    assert load_scenes(SEEDS, *GRID, cache_dir=tmp_path).cached == 1
    # a file of another world (key) copied into this key's folder
    with np.load(second) as stored:
        arrays = {k: stored[k] for k in stored.files}
    arrays["key"] = np.array("another world")
    np.savez(second, **arrays)
    scenes = load_scenes(SEEDS, *GRID, cache_dir=tmp_path)
    assert scenes.cached == 1
    assert np.array_equal(scenes.labels, load_scenes(SEEDS, *GRID, cache=False).labels)


def test_the_cache_key_follows_the_world_and_the_grid():
    assert cache_key(0.8, 8.0, world="a") != cache_key(0.8, 8.0, world="b")
    assert cache_key(0.8, 8.0, world="a") != cache_key(0.8, 16.0, world="a")


def test_no_cache_writes_nothing(tmp_path):
    load_scenes(SEEDS[:1], *GRID, cache=False, cache_dir=tmp_path)
    assert not _files(tmp_path)


def test_the_cache_folder_follows_hcp_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("HCP_CACHE", str(tmp_path))
    load_scenes(SEEDS[:1], *GRID)
    assert _files(tmp_path / "demo")


def test_load_scenes_rejects_no_seeds():
    with pytest.raises(ValueError, match="seeds"):
        load_scenes([], *GRID)


# -- the iid floor of CovGap ----------------------------------------------------------------------
def _floor_reference(n, m, alpha):
    """E|Bin(m, C)/m - (1 - α)| with C ~ Beta(k, n + 1 - k), exactly: the count is
    beta-binomial; averaged over the occupied classes (index ≥ 1) with test rows."""
    gaps = []
    for y in range(1, len(n)):
        if m[y] == 0:
            continue
        k = math.ceil((n[y] + 1) * (1 - alpha[y]))
        if k > n[y]:
            gaps.append(alpha[y])  # an infinite threshold covers every test row
            continue
        total = 0.0
        for b in range(m[y] + 1):
            total += stats.betabinom.pmf(b, m[y], k, n[y] + 1 - k) * abs(b / m[y]
                                                                          - (1 - alpha[y]))
        gaps.append(total)
    return sum(gaps) / len(gaps)


@pytest.mark.parametrize("n, m, alpha", [
    ([500, 40, 9, 200], [900, 60, 20, 0], [0.01, 0.1, 0.3, 0.2]),
    ([50, 3, 120], [70, 15, 300], [0.5, 0.1, 0.05]),
])
def test_iid_floor_matches_the_exact_beta_binomial_expectation(n, m, alpha):
    estimate = iid_covgap_floor(n, m, alpha, draws=40_000, seed=3)
    exact = _floor_reference(n, m, alpha)
    assert estimate == pytest.approx(exact, abs=0.003)
    assert iid_covgap_floor(n, m, alpha, draws=2000, seed=3) == \
        iid_covgap_floor(n, m, alpha, draws=2000, seed=3)


def test_iid_floor_is_what_a_simulated_exact_cccp_shows():
    """Simulate CCCP itself on continuous scores (exactly exchangeable): the mean CovGap over
    many repetitions matches the floor."""
    rng = np.random.default_rng(5)
    n, m, alpha = np.array([0, 30, 80]), np.array([0, 40, 150]), np.array([0.5, 0.1, 0.2])
    gaps = []
    for _ in range(3000):
        gap = []
        for y in (1, 2):
            k = math.ceil((n[y] + 1) * (1 - alpha[y]))
            threshold = np.sort(rng.random(n[y]))[k - 1]
            gap.append(abs((rng.random(m[y]) <= threshold).mean() - (1 - alpha[y])))
        gaps.append(np.mean(gap))
    assert iid_covgap_floor(n, m, alpha, draws=20_000) == pytest.approx(np.mean(gaps),
                                                                       abs=0.003)


def test_iid_floor_rejects_bad_counts():
    with pytest.raises(ValueError, match="shapes"):
        iid_covgap_floor([1, 2], [1], [0.1, 0.1])
    with pytest.raises(ValueError, match="counts"):
        iid_covgap_floor([1, -2], [1, 1], [0.1, 0.1])
    assert math.isnan(iid_covgap_floor([5, 5], [5, 0], [0.1, 0.1]))


# -- the split runner --------------------------------------------------------------------------
def _scene_rows(seed: int, n_scenes: int = 12) -> SceneRows:
    rng = np.random.default_rng(seed)
    counts = rng.integers(300, 500, size=n_scenes)
    n = int(counts.sum())
    labels = rng.choice(20, size=n, p=np.r_[0.6, np.full(19, 0.4 / 19)])
    logits = rng.normal(size=(n, 20))
    logits[np.arange(n), labels] += 2.5
    probabilities = np.exp(logits) / np.exp(logits).sum(1, keepdims=True)
    return SceneRows(probabilities.astype(np.float32), labels.astype(np.int64),
                     np.arange(n) % 32768, rng.random(n) < 0.6,
                     np.concatenate([[0], np.cumsum(counts)]))


def test_split_runner_workers_give_the_sequential_numbers():
    rows = {"a": {"base": _scene_rows(1), "depth-up": _scene_rows(2)}}
    config = quick_config().replace(n_val=12, n_table1=2, split_seeds=(0, 1, 2),
                                    floor_draws=500)
    splits = [split_scenes(12, config.calibration_fraction, s) for s in config.split_seeds]
    results = []
    for threads in (1, 2):
        with SplitRunner(rows, splits, config.replace(threads=threads)) as runner:
            results.append(runner.collect()["a"])
    one, two = results
    assert one["per_seed"] == two["per_seed"]
    assert [r["seed"] for r in one["per_seed"]] == [0, 1, 2]
    entry = one["table2"]["base/CCCP"]
    values = entry["per_seed"]["AvgSize"]
    assert entry["AvgSize"] == pytest.approx(np.mean(values))
    assert entry["AvgSize_std"] == pytest.approx(np.std(values, ddof=1))
    assert set(one["voxel_split"]) == {"base/SCP", "base/CCCP", "base/HCP", "base/HCP paper"}
    assert "base/HCP even" in one["per_seed"][0]["table2"]  # the first split only
    assert "base/HCP even" not in one["per_seed"][1]["table2"]


