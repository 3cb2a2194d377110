"""Conformity scores: pure functions of probability rows (low score = label looks right).

Label scores take ``(n, K)`` probabilities and return ``(n, K)`` scores for every label, or
``(n,)`` scores of the given ``labels``. Geometric scores (``occupied``, ``kl``) do not depend on
the label and return ``(n,)``. Every score is computed in float64 from the given values
(float16 and float32 values are exact in float64), so a row's score never depends on the input
dtype. A torch tensor (or another Array API array) gives scores of its own namespace on its
device, equal to the numpy scores bit for bit (LAC on the device, the others via the host).

Every score of a row is a function of that row alone, computed in one fixed order of float64
operations: sums over the class axis are left-to-right accumulations over the columns
(:func:`row_sum`), vectorized over rows, never a reduction whose order numpy picks from the
array's shape, memory layout or thread count. So a row's score is the same bit for bit whether
it is scored alone, in a batch of any size, in any chunk of a stream, from a C- or
Fortran-ordered array or a strided view — which is what makes ``fit`` and ``fit_streaming``
agree bit for bit and ``predict_set(X[i:i + 1])`` equal ``predict_set(X)[i]``.

Randomized scores (``aps``/``raps`` with ``randomized=True``) draw their uniforms from the row
itself (:func:`score_uniforms`), so they keep both properties too.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from hcp._array_api import foreign_namespace, on_host, take_labels
from hcp._validation import (
    BLOCK_ROWS,
    check_class_set,
    check_integer,
    check_random_state,
    check_real,
)

__all__ = [
    "DEFAULT_EPSILON",
    "LABEL_SCORES",
    "GEOMETRIC_SCORES",
    "GEOMETRIC_SCORE_NAMES",
    "lac_scores",
    "aps_scores",
    "raps_scores",
    "topk_scores",
    "occupied_scores",
    "kl_scores",
    "background_mask",
    "row_sum",
    "score_uniforms",
]

#: Default ε of the KL score's reference ``O = (ε, 1, …, 1)`` (paper Eq. 3). A smaller ε weighs
#: the empty-class probability more (ε → 0 ranks rows by p_empty alone, like ``occupied``);
#: ε = 1 ranks by entropy alone. 1e-3 keeps both terms on comparable scales for softmax outputs:
#: log(1/ε) ≈ 6.9 against an entropy of at most log K ≈ 3 for K = 20.
DEFAULT_EPSILON = 1e-3

def _as_float64(probabilities: Any) -> np.ndarray:
    return np.asarray(probabilities).astype(np.float64, copy=False)


def row_sum(values: Any, columns: Any = None) -> np.ndarray:
    """Float64 sums of each row's entries in ``columns``, added left to right.

    The one summation order of the package: ``((v_c0 + v_c1) + v_c2) + …`` in float64 for every
    row, whatever the number of rows, the memory layout or the thread count (``np.sum`` picks a
    pairwise or a strided order from the array's shape, which changes a sum's last bit).

    Examples
    --------
    >>> row_sum(np.array([[0.1, 0.2, 0.3]], dtype=np.float32), [0, 2]).tolist()
    [0.4000000134110451]
    """
    values = np.asarray(values)
    picked = range(values.shape[1]) if columns is None else np.asarray(columns).tolist()
    total = np.zeros(values.shape[0], dtype=np.float64)
    for column in picked:  # a loop over the K classes, vectorized over rows
        total += values[:, column]
    return total


def _gather(matrix: np.ndarray, labels: Any) -> np.ndarray:
    labels = np.asarray(labels, dtype=np.int64)
    return np.take_along_axis(matrix, labels[:, None], axis=1)[:, 0]


def lac_scores(probabilities: Any, labels: Any = None) -> np.ndarray:
    """LAC / THR score ``1 - p_y`` (the paper's "class score").

    Examples
    --------
    >>> lac_scores([[0.7, 0.3]], [1]).tolist()
    [0.7]
    """
    xp = foreign_namespace(probabilities)
    if xp is not None:  # one correctly rounded subtraction: exact on any IEEE device
        if labels is None:
            return 1.0 - xp.astype(probabilities, xp.float64)
        if foreign_namespace(labels) is None:
            return on_host(lac_scores, probabilities, labels)
        return 1.0 - xp.astype(take_labels(probabilities, labels, xp), xp.float64)
    if labels is None:
        return 1.0 - _as_float64(probabilities)
    probabilities = np.asarray(probabilities)
    return lac_scores_of_rows(probabilities, np.arange(probabilities.shape[0]), labels)


def lac_scores_of_rows(probabilities: np.ndarray, rows: np.ndarray, labels: Any) -> np.ndarray:
    """:func:`lac_scores` of the rows ``rows`` of a numpy array (``labels``: theirs), without
    gathering the rows: ``1 - p_y`` read at each row's label.

    Examples
    --------
    >>> lac_scores_of_rows(np.array([[0.7, 0.3], [0.2, 0.8]]), np.array([1]), [0]).tolist()
    [0.8]
    """
    labels = np.asarray(labels, dtype=np.int64)
    rows = np.asarray(rows, dtype=np.int64)
    k = probabilities.shape[1]
    if probabilities.flags.c_contiguous:
        # Flat gather: ~25 % faster than P[rows, labels] on (n, 20) rows.
        picked = probabilities.reshape(-1)[rows * k + labels]
    else:  # other layouts without a copy of the whole array
        picked = probabilities[rows, labels]
    return 1.0 - picked.astype(np.float64)


def _descending_order(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    order = np.argsort(-p, axis=1, kind="stable")
    return order, np.take_along_axis(p, order, axis=1)


def _tie_bounds(sorted_desc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First and last position of each entry's tie group in descending-sorted rows."""
    n, k = sorted_desc.shape
    positions = np.broadcast_to(np.arange(k), (n, k))
    is_start = np.ones((n, k), dtype=bool)
    is_start[:, 1:] = sorted_desc[:, 1:] != sorted_desc[:, :-1]
    is_end = np.ones((n, k), dtype=bool)
    is_end[:, :-1] = is_start[:, 1:]
    start = np.maximum.accumulate(np.where(is_start, positions, 0), axis=1)
    end = np.minimum.accumulate(np.where(is_end, positions, k - 1)[:, ::-1], axis=1)[:, ::-1]
    return start, end


def _scatter_back(order: np.ndarray, values_sorted: np.ndarray) -> np.ndarray:
    out = np.empty_like(values_sorted)
    np.put_along_axis(out, order, values_sorted, axis=1)
    return out


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX_1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX_2 = np.uint64(0x94D049BB133111EB)


def _mix(z: np.ndarray) -> np.ndarray:
    """The SplitMix64 finalizer on uint64 arrays (wrapping arithmetic)."""
    z = (z ^ (z >> np.uint64(30))) * _MIX_1
    z = (z ^ (z >> np.uint64(27))) * _MIX_2
    return z ^ (z >> np.uint64(31))


def _score_key(random_state: Any) -> np.uint64:
    key = check_random_state(random_state)
    if key is None:
        return np.uint64(0)
    return np.random.SeedSequence(key).generate_state(1, np.uint64)[0]


def score_uniforms(probabilities: Any, random_state: int | None = None) -> np.ndarray:
    """The uniforms of the randomized scores: one per row and label, a function of the row.

    ``u[i, y]`` is a pseudo-random number in ``[0, 1)`` computed from the float64 bit patterns
    of row ``i`` (``-0.0`` read as ``+0.0``), the label ``y`` and ``random_state`` (a
    non-negative integer; ``None`` is key 0). Precisely, with ``m`` the SplitMix64 finalizer
    and ``g = 0x9E3779B97F4A7C15``: ``h = key``, then ``h = m(h ^ bits(p_c))`` for
    ``c = 0..K-1``, and ``u[i, y] = (m(h + (y + 1) g) >> 11) / 2**53``, all in wrapping
    uint64 arithmetic; the key of a seed ``s`` is ``SeedSequence(s).generate_state(1,
    uint64)[0]``.

    Why a function of the row rather than a stream of draws: a row gets the same uniform in
    every call, batch, chunk and dtype (so streaming and distributed fits equal the in-memory
    fit, and a row's set does not depend on its batch), while calibration and test rows — being
    different rows — get independent uniforms. For a fixed ``random_state`` the randomized
    score is then a fixed function of ``(x, y)``, and the conformal guarantee holds over the
    data for every seed. Identical rows share their uniforms (their scores tie, as without
    randomization).

    Examples
    --------
    >>> u = score_uniforms([[0.5, 0.5], [0.5, 0.5], [0.2, 0.8]], random_state=3)
    >>> bool((u[0] == u[1]).all()), bool(u[0, 0] != u[0, 1]), u.shape
    (True, True, (3, 2))
    """
    key = _score_key(random_state)
    p = np.asarray(probabilities)
    n, k = p.shape
    h = np.full(n, key, dtype=np.uint64)
    for column in range(k):  # a loop over the K classes, vectorized over rows
        bits = np.ascontiguousarray(p[:, column], dtype=np.float64) + 0.0
        h = _mix(h ^ bits.view(np.uint64))
    labels = (np.arange(1, k + 1, dtype=np.uint64) * _GOLDEN)[None, :]
    return (_mix(h[:, None] + labels) >> np.uint64(11)).astype(np.float64) * 2.0**-53


def aps_scores(
    probabilities: Any,
    labels: Any = None,
    *,
    randomized: bool = False,
    random_state: Any = None,
) -> np.ndarray:
    """APS score: probability mass of the labels at least as likely as ``y``.

    Non-randomized: ``s(x, y) = sum_j p_j [p_j >= p_y]`` (ties count together, so the score and
    the sets do not depend on the order of tied classes). Randomized:
    ``sum_j p_j [p_j > p_y] + u_y * p_y`` with one uniform ``u_y`` per row and label, the
    function of the row given by :func:`score_uniforms` (the same row always gets the same
    uniforms; see there for why this keeps the coverage guarantee under a fixed seed).

    Examples
    --------
    >>> aps_scores([[0.5, 0.3, 0.2]]).round(3).tolist()
    [[0.5, 0.8, 1.0]]
    """
    if foreign_namespace(probabilities) is not None:
        return on_host(aps_scores, probabilities, labels, randomized=randomized,
                       random_state=random_state)
    p = _as_float64(probabilities)
    order, sorted_desc = _descending_order(p)
    cumulative = np.cumsum(sorted_desc, axis=1)
    start, end = _tie_bounds(sorted_desc)
    if randomized:
        before = np.take_along_axis(cumulative, np.maximum(start - 1, 0), axis=1)
        above = np.where(start > 0, before, 0.0)
        uniforms = np.take_along_axis(score_uniforms(p, random_state), order, axis=1)
        scores_sorted = above + uniforms * sorted_desc
    else:
        scores_sorted = np.take_along_axis(cumulative, end, axis=1)
    scores = _scatter_back(order, scores_sorted)
    return scores if labels is None else _gather(scores, labels)


def _ranks(p: np.ndarray) -> np.ndarray:
    """1-based rank of each label: 1 + number of labels strictly more likely."""
    order, sorted_desc = _descending_order(p)
    start, _ = _tie_bounds(sorted_desc)
    return _scatter_back(order, (start + 1).astype(np.float64))


def raps_scores(
    probabilities: Any,
    labels: Any = None,
    *,
    penalty: float = 0.01,
    k_reg: int = 1,
    randomized: bool = False,
    random_state: Any = None,
) -> np.ndarray:
    """RAPS score: APS plus ``penalty * max(0, rank(y) - k_reg)`` (rank 1 = most likely).

    Examples
    --------
    >>> raps_scores([[0.5, 0.3, 0.2]], penalty=0.1, k_reg=1).round(3).tolist()
    [[0.5, 0.9, 1.2]]
    """
    if foreign_namespace(probabilities) is not None:
        return on_host(raps_scores, probabilities, labels, penalty=penalty, k_reg=k_reg,
                       randomized=randomized, random_state=random_state)
    penalty = check_real(penalty, "penalty", low=0)
    k_reg = check_integer(k_reg, "k_reg", low=0)
    p = _as_float64(probabilities)
    scores = aps_scores(p, randomized=randomized, random_state=random_state)
    scores = scores + penalty * np.maximum(_ranks(p) - k_reg, 0.0)
    return scores if labels is None else _gather(scores, labels)


def topk_scores(probabilities: Any, labels: Any = None) -> np.ndarray:
    """Top-k score: the 1-based rank of ``y`` (ties share the best rank).

    Examples
    --------
    >>> topk_scores([[0.2, 0.5, 0.3]]).tolist()
    [[3.0, 1.0, 2.0]]
    """
    if foreign_namespace(probabilities) is not None:
        return on_host(topk_scores, probabilities, labels)
    scores = _ranks(_as_float64(probabilities))
    return scores if labels is None else _gather(scores, labels)


def background_mask(n_classes: int, empty_class: Any = 0) -> np.ndarray:
    """Boolean mask of length K marking the background (empty) classes.

    Examples
    --------
    >>> background_mask(4, [0, 3]).tolist()
    [True, False, False, True]
    """
    mask = np.zeros(n_classes, dtype=bool)
    mask[check_class_set(empty_class, n_classes, "empty_class")] = True
    if mask.all():
        raise ValueError("empty_class: every class is marked as background")
    return mask


def occupied_scores(probabilities: Any, empty_class: Any = 0) -> np.ndarray:
    """Geometric score ``1 - sum of the non-empty probabilities`` (low = looks occupied).

    Examples
    --------
    >>> occupied_scores([[0.9, 0.05, 0.05], [0.2, 0.5, 0.3]]).round(3).tolist()
    [0.9, 0.2]
    """
    if foreign_namespace(probabilities) is not None:
        return on_host(occupied_scores, probabilities, empty_class)
    p = np.asarray(probabilities)
    occupied = ~background_mask(p.shape[1], empty_class)
    return 1.0 - row_sum(p, np.flatnonzero(occupied))


def kl_scores(
    probabilities: Any, empty_class: Any = 0, epsilon: float = DEFAULT_EPSILON
) -> np.ndarray:
    """KL geometric score of the paper's Eq. 3 (low = looks occupied).

    ``s(x) = KL(p || O)`` with reference ``O = (ε, 1, …, 1)``:
    ``sum_{i in B} p_i log(p_i / ε) + sum_{i not in B} p_i log p_i`` with ``0 log 0 = 0`` and
    ``B`` the background classes; equivalently ``-H(p) + p_B log(1/ε)``.

    Examples
    --------
    >>> kl_scores([[1.0, 0.0], [0.0, 1.0]], epsilon=0.5).round(4).tolist()
    [0.6931, 0.0]
    """
    if foreign_namespace(probabilities) is not None:
        return on_host(kl_scores, probabilities, empty_class, epsilon)
    epsilon = check_real(epsilon, "epsilon", low=0, low_open=True)
    p = np.asarray(probabilities)
    background = np.flatnonzero(background_mask(p.shape[1], empty_class))
    return _kl_scores(p, background, -np.log(epsilon))


def _kl_scores(p: np.ndarray, background: np.ndarray,
                        log_inverse_epsilon: float) -> np.ndarray:
    """:func:`kl_scores` of a numpy array with the background columns and ``log(1/ε)``
    already resolved (the estimators' hot path: no argument checks, the same arithmetic)."""
    out = np.empty(p.shape[0], dtype=np.float64)
    # Row blocks keep the float64 copy and the logs in cache (2-3x faster than whole-array
    # passes); every row's arithmetic is the same whatever the block size or layout.
    for start in range(0, p.shape[0], BLOCK_ROWS):
        block = p[start : start + BLOCK_ROWS].astype(np.float64)
        plogp = np.zeros_like(block)
        np.log(block, out=plogp, where=block > 0)
        plogp *= block
        out[start : start + BLOCK_ROWS] = row_sum(plogp) + log_inverse_epsilon * row_sum(
            block, background
        )
    return out


#: Label-conditional scores by name.
LABEL_SCORES: dict[str, Callable[..., np.ndarray]] = {
    "lac": lac_scores,
    "aps": aps_scores,
    "raps": raps_scores,
    "topk": topk_scores,
}

#: Label-free geometric scores by name (HCP also accepts ``"lac"``, which is per rare class).
GEOMETRIC_SCORES: dict[str, Callable[..., np.ndarray]] = {
    "occupied": occupied_scores,
    "kl": kl_scores,
}

#: The geometric scores HCP's gate accepts: the two above and ``"lac"`` (the paper's "class"
#: score, which depends on the rare class it is computed for).
GEOMETRIC_SCORE_NAMES = ("kl", "lac", "occupied")
