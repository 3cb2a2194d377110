"""Specification of the direct-modeling loss."""

from __future__ import annotations

import math

import pytest
import torch

from hcp.depth_up import gaussian_kl_loss


def slow_loss(depth, mean, sigma, mask=None):
    terms = []
    for i, d in enumerate(depth.reshape(-1).tolist()):
        if not (math.isfinite(d) and d > 0):
            continue
        if mask is not None and not bool(mask.reshape(-1)[i]):
            continue
        m, s = float(mean.reshape(-1)[i]), float(sigma.reshape(-1)[i])
        terms.append((d - m) ** 2 / (2 * s * s) + math.log(s))
    return sum(terms) / len(terms)


def test_equals_the_formula():
    generator = torch.Generator().manual_seed(0)
    depth = torch.rand(2, 5, 6, generator=generator, dtype=torch.float64) * 40 + 1
    depth[0, 0, :3] = torch.tensor([0.0, float("nan"), -1.0])
    mean = depth + torch.randn(2, 5, 6, generator=generator, dtype=torch.float64)
    sigma = torch.rand(2, 5, 6, generator=generator, dtype=torch.float64) + 0.1
    assert float(gaussian_kl_loss(depth, mean, sigma)) == pytest.approx(
        slow_loss(depth, mean, sigma), rel=1e-12
    )


def test_mask_selects_pixels():
    generator = torch.Generator().manual_seed(1)
    depth = torch.rand(4, 4, generator=generator, dtype=torch.float64) + 1
    mean = torch.rand(4, 4, generator=generator, dtype=torch.float64) + 1
    sigma = torch.rand(4, 4, generator=generator, dtype=torch.float64) + 0.2
    mask = torch.rand(4, 4, generator=generator) > 0.5
    assert float(gaussian_kl_loss(depth, mean, sigma, mask)) == pytest.approx(
        slow_loss(depth, mean, sigma, mask), rel=1e-12
    )


def test_gradient_matches_the_analytic_one():
    depth = torch.tensor([3.0, 5.0], dtype=torch.float64)
    mean = torch.tensor([2.0, 5.5], dtype=torch.float64, requires_grad=True)
    sigma = torch.tensor([0.5, 2.0], dtype=torch.float64, requires_grad=True)
    gaussian_kl_loss(depth, mean, sigma).backward()
    expected_mean = -(depth - mean.detach()) / sigma.detach() ** 2 / 2
    expected_sigma = (-(depth - mean.detach()) ** 2 / sigma.detach() ** 3 + 1 / sigma.detach()) / 2
    torch.testing.assert_close(mean.grad, expected_mean)
    torch.testing.assert_close(sigma.grad, expected_sigma)


def test_invalid_sigma_is_ignored_where_there_is_no_ground_truth():
    depth = torch.tensor([0.0, 2.0])
    loss = gaussian_kl_loss(depth, torch.tensor([1.0, 2.0]), torch.tensor([float("nan"), 1.0]))
    assert float(loss) == 0.0


def test_no_valid_pixel_gives_zero_with_a_working_backward():
    mean = torch.ones(3, requires_grad=True)
    sigma = torch.ones(3, requires_grad=True)
    loss = gaussian_kl_loss(torch.zeros(3), mean, sigma)
    loss.backward()
    assert float(loss.detach()) == 0.0
    assert float(mean.grad.abs().sum()) == 0.0 and float(sigma.grad.abs().sum()) == 0.0


def test_non_positive_sigma_on_a_valid_pixel_raises():
    with pytest.raises(ValueError, match=r"sigma: value -0.5 at index \(1,\)"):
        gaussian_kl_loss(torch.ones(2), torch.ones(2), torch.tensor([1.0, -0.5]))


def test_non_finite_mean_on_a_valid_pixel_raises():
    with pytest.raises(ValueError, match="mean: non-finite"):
        gaussian_kl_loss(torch.ones(2), torch.tensor([1.0, float("inf")]), torch.ones(2))


def test_shape_mismatch_raises():
    with pytest.raises(ValueError, match="sigma: shape"):
        gaussian_kl_loss(torch.ones(2, 2), torch.ones(2, 2), torch.ones(4))


def test_mask_must_be_bool():
    with pytest.raises(TypeError, match="mask"):
        gaussian_kl_loss(torch.ones(2), torch.ones(2), torch.ones(2), torch.ones(2))


def test_mask_shape_mismatch_raises():
    with pytest.raises(ValueError, match="mask: shape"):
        gaussian_kl_loss(
            torch.ones(2), torch.ones(2), torch.ones(2), torch.ones(3, dtype=torch.bool)
        )


def test_integer_depth_raises():
    with pytest.raises(TypeError, match="depth"):
        gaussian_kl_loss(torch.ones(2, dtype=torch.int64), torch.ones(2), torch.ones(2))
