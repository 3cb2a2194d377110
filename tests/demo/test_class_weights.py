"""The occupancy networks' cross-entropy weights: the inverse-frequency rule and empty_weight."""

import numpy as np
import pytest

pytest.importorskip("torch")

from hcp.demo.config import TrainConfig, family_config  # noqa: E402
from hcp.demo.network import MAX_INVERSE_FREQUENCY_WEIGHT, class_weights  # noqa: E402


def test_inverse_frequency_is_the_count_ratio_capped():
    labels = np.array([0] * 1000 + [1] * 10 + [2] * 1 + [255] * 7)
    weights = class_weights(labels, 4, "inverse-frequency").numpy()
    # class 2 (ratio 1000) and the absent class 3 (ratio inf) get the cap
    np.testing.assert_allclose(weights, [1.0, 100.0, MAX_INVERSE_FREQUENCY_WEIGHT,
                                         MAX_INVERSE_FREQUENCY_WEIGHT])


@pytest.mark.parametrize("rule", ["inverse-sqrt", "inverse-frequency", "inverse-log"])
def test_empty_weight_scales_only_class_zero(rule):
    labels = np.array([0] * 50 + [1] * 5 + [2] * 2)
    plain = class_weights(labels, 3, rule).numpy()
    scaled = class_weights(labels, 3, rule, empty_weight=4.0).numpy()
    np.testing.assert_allclose(scaled[0], 4.0 * plain[0], rtol=1e-6)
    np.testing.assert_array_equal(scaled[1:], plain[1:])


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf"), True, "2"])
def test_empty_weight_must_be_positive_and_finite(bad):
    with pytest.raises(ValueError, match="empty_weight"):
        class_weights(np.array([0, 1]), 2, empty_weight=bad)
    with pytest.raises(ValueError, match="empty_weight"):
        TrainConfig(empty_weight=bad)


def test_weights_json_without_empty_weight_reads_as_one():
    values = family_config("default").as_dict()
    del values["empty_weight"]  # a weights.json written before the field existed
    assert TrainConfig.from_dict(values).empty_weight == 1.0
