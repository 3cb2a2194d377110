"""The report summary's verdict on HCP against CCCP, from the headroom and the paired change."""

import numpy as np
import pytest

pytest.importorskip("torch")

from hcp.demo.summary_section import _conclusion, reference_profile  # noqa: E402


def _record(hcp_sizes, headroom):
    cccp_sizes = [0.40, 0.41, 0.39, 0.40, 0.42]

    def entry(sizes, gaps):
        return {"CovGap": sum(gaps) / len(gaps), "CovGap_std": 0.003,
                "AvgSize": sum(sizes) / len(sizes), "AvgSize_std": 0.01,
                "per_seed": {"AvgSize": sizes, "CovGap": gaps}}

    return {"headroom": {"cccp_mass_outside_gate": headroom},
            "table2": {"base/CCCP": entry(cccp_sizes, [0.03] * 5),
                       "base/HCP": entry(hcp_sizes, [0.03] * 5),
                       "base/HCP paper": entry(cccp_sizes, [0.03] * 5),
                       "base/SCP": entry([0.3] * 5, [0.1, 0.11, 0.1, 0.12, 0.1])}}


NOISY_EQUAL = [0.405, 0.41, 0.395, 0.40, 0.425]   # +0.5 % on average, inside the spread
SMALLER = [0.36, 0.37, 0.35, 0.36, 0.38]          # about -10 % on every split


def test_equal_sets_with_little_headroom_say_there_was_nothing_to_remove():
    text = _conclusion("net", _record(NOISY_EQUAL, 0.004))
    assert "within the split spread" in text and "almost none" in text
    assert "although" not in text


def test_equal_sets_with_headroom_say_why_the_gate_did_not_pay():
    text = _conclusion("net", _record(NOISY_EQUAL, 0.053))
    assert "although 5.3 % of CCCP's set entries lie outside the gate" in text
    assert "almost none" not in text


def test_smaller_sets_beyond_the_spread_are_reported_as_smaller():
    text = _conclusion("net", _record(SMALLER, 0.12))
    assert "smaller than CCCP's" in text and "at most 12.0 %" in text


def test_reference_profile_is_stored_per_metric():
    table1 = {"base": {"IoU": 60.0, "mIoU": 20.0, "Precision": 62.0, "Recall": 71.9}}
    profile = reference_profile("voxformer-like", table1)
    assert {m: e["inside"] for m, e in profile.items()} == {
        "IoU": False, "mIoU": False, "Precision": True, "Recall": True}
    assert profile["IoU"] == {"value": 60.0, "target": 44.0, "tolerance": 8.0, "inside": False}


def test_headroom_of_exactly_the_small_share_is_not_near_zero():
    # SMALL_HEADROOM is the first share that is not "near zero" (below it: nothing to remove).
    from hcp.demo.tables import SMALL_HEADROOM

    text = _conclusion("net", _record(NOISY_EQUAL, SMALL_HEADROOM))
    assert f"although {100 * SMALL_HEADROOM:.1f} % of CCCP's set entries" in text
    assert "almost none" not in text
    below = _conclusion("net", _record(NOISY_EQUAL, SMALL_HEADROOM - 1e-9))
    assert "almost none" in below and "although" not in below


def test_an_equal_verdict_keeps_the_sign_of_the_change():
    # Inside the spread the change is reported signed (a slight decrease reads as one);
    # beyond it the verdict's word carries the direction and the number is its size.
    from hcp.demo.tables import paired_change

    slightly_smaller = [0.395, 0.405, 0.385, 0.40, 0.415]  # -1.0 % to -0.5 %, inside the spread
    record = _record(slightly_smaller, 0.004)
    change, std, _ = paired_change(record["table2"], "base/HCP", "base/CCCP")
    assert change < 0
    text = _conclusion("net", record)
    assert "within the split spread" in text
    assert f"AvgSize change {change:+.2f} ± {std:.2f} %" in text
    smaller = _record(SMALLER, 0.12)
    change, std, _ = paired_change(smaller["table2"], "base/HCP", "base/CCCP")
    assert f"{-change:+.2f} ± {std:.2f}" in _conclusion("net", smaller)


def test_a_metric_on_the_edge_of_its_band_is_inside():
    # |value - target| <= tolerance: the band's edges belong to it (IoU 44 ± 8, mIoU 13 ± 6).
    table1 = {"base": {"IoU": 52.0, "mIoU": 7.0, "Precision": 62.0, "Recall": 60.0}}
    profile = reference_profile("voxformer-like", table1)
    assert profile["IoU"]["inside"] and profile["mIoU"]["inside"]
    table1["base"]["IoU"] = float(np.nextafter(52.0, np.inf))
    assert not reference_profile("voxformer-like", table1)["IoU"]["inside"]
