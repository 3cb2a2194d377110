import numpy as np
import pytest
from rowdata import make_rows

from hcp.alpha import (
    class_error_rates,
    even_occupied_alpha,
    marginal_alpha,
    scaled_error_alpha,
    semantic_alpha,
)


def test_class_error_rates_equal_counting_reference():
    p, y = make_rows(800, 5, seed=0)
    pred = p.argmax(1)
    want = [np.mean(pred[y == c] != c) for c in range(5)]
    np.testing.assert_allclose(class_error_rates(p, y), want)


def test_scaled_error_alpha_protocol():
    p, y = make_rows(800, 5, seed=0)
    np.testing.assert_allclose(scaled_error_alpha(p, y, 0.86),
                               np.clip(0.86 * class_error_rates(p, y), 1e-4, None))
    with pytest.raises(ValueError, match="scale"):
        scaled_error_alpha(p, y, 1.0)


def test_proposition_1_split_multiplies_back():
    alpha, occupied = np.array([0.1, 0.2, 0.3]), np.array([0.05, 0.1, 0.2])
    a_s = semantic_alpha(alpha, occupied)
    np.testing.assert_allclose((1 - a_s) * (1 - occupied), 1 - alpha)
    assert semantic_alpha(0.1, 1.0) == -np.inf
    a_o = even_occupied_alpha(alpha)
    np.testing.assert_allclose(semantic_alpha(alpha, a_o), a_o)


def test_marginal_alpha_weights_by_frequency():
    assert marginal_alpha([0.5, 0.1, 0.3], [0, 0, 1, 2, 2, 2], 3, exclude=0) == pytest.approx(0.25)
