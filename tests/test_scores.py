import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from hcp.scores import (
    aps_scores,
    background_mask,
    kl_scores,
    lac_scores,
    occupied_scores,
    raps_scores,
    topk_scores,
)


def slow_aps(p):
    n, k = p.shape
    out = np.zeros((n, k))
    for i in range(n):
        for y in range(k):
            out[i, y] = sum(float(p[i, j]) for j in range(k) if p[i, j] >= p[i, y])
    return out


def slow_rank(p):
    n, k = p.shape
    return np.array([[1 + sum(p[i, j] > p[i, y] for j in range(k)) for y in range(k)]
                     for i in range(n)], dtype=float)


def slow_kl(row, background, eps):
    total = 0.0
    for i, value in enumerate(map(float, row)):
        if value > 0:
            total += value * np.log(value / eps) if i in background else value * np.log(value)
    return total


probability_rows = arrays(np.float64, (7, 4), elements=st.floats(0, 1)).map(
    lambda a: (a + 1e-3) / (a + 1e-3).sum(axis=1, keepdims=True)
)


@given(probability_rows)
@settings(max_examples=50, deadline=None)
def test_aps_and_topk_equal_slow_reference(p):
    np.testing.assert_allclose(aps_scores(p), slow_aps(p), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(topk_scores(p), slow_rank(p))


def test_aps_handles_ties_symmetrically():
    p = np.array([[0.4, 0.3, 0.3]])
    np.testing.assert_allclose(aps_scores(p), [[0.4, 1.0, 1.0]])
    np.testing.assert_array_equal(topk_scores(p), [[1, 2, 2]])


def test_label_versions_gather_the_matrix(rows):
    p, y = rows
    for function in (lac_scores, aps_scores, raps_scores, topk_scores):
        np.testing.assert_array_equal(function(p, y), function(p)[np.arange(len(y)), y])


def test_randomized_aps_bounds_and_seed(rows):
    p, _ = rows
    a = aps_scores(p, randomized=True, random_state=0)
    b = aps_scores(p, randomized=True, random_state=0)
    np.testing.assert_array_equal(a, b)
    deterministic = aps_scores(p)
    assert np.all(a <= deterministic + 1e-12) and np.all(a >= deterministic - p - 1e-12)


def test_raps_adds_rank_penalty(rows):
    p, _ = rows
    got = raps_scores(p[:50], penalty=0.2, k_reg=2)
    expected = aps_scores(p[:50]) + 0.2 * np.maximum(slow_rank(p[:50]) - 2, 0)
    np.testing.assert_allclose(got, expected, atol=1e-12)


def test_lac_is_float64_for_every_dtype(rows):
    p, y = rows
    for dtype in (np.float16, np.float32):
        low = p.astype(dtype)
        assert lac_scores(low).dtype == np.float64
        np.testing.assert_array_equal(lac_scores(low, y), 1.0 - low.astype(np.float64)[
            np.arange(len(y)), y])


def test_geometric_scores_equal_slow_reference(rows):
    p, _ = rows
    for background in ([0], [0, 3]):
        got = kl_scores(p[:100], background, epsilon=0.01)
        want = [slow_kl(row, background, 0.01) for row in p[:100]]
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
        occ = occupied_scores(p[:100], background)
        want_occ = [1 - sum(r[i] for i in range(p.shape[1]) if i not in background)
                    for r in p[:100]]
        np.testing.assert_allclose(occ, want_occ, atol=1e-12)


def test_kl_identity_with_entropy(rows):
    p, _ = rows
    entropy = -np.sum(np.where(p > 0, p * np.log(p), 0), axis=1)
    np.testing.assert_allclose(kl_scores(p, 0, 1e-3), -entropy + p[:, 0] * np.log(1e3),
                               atol=1e-12)


def test_kl_zero_probabilities_are_fine():
    assert np.isfinite(kl_scores(np.array([[0.0, 1.0, 0.0]]))).all()


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: kl_scores([[0.5, 0.5]], epsilon=0), "epsilon"),
        (lambda: background_mask(3, [0, 1, 2]), "every class"),
        (lambda: background_mask(3, 5), "outside 0..2"),
        (lambda: background_mask(3, [1, 1]), "repeated"),
        (lambda: raps_scores([[0.5, 0.5]], penalty=-1), "penalty"),
        (lambda: raps_scores([[0.5, 0.5]], k_reg=-1), "k_reg"),
    ],
)
def test_bad_input(call, message):
    with pytest.raises((ValueError, TypeError), match=message):
        call()
