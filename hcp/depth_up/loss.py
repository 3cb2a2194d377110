"""The direct-modeling loss of Depth-UP: Gaussian negative log-likelihood of the true depth."""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["gaussian_kl_loss"]


def _first_position(mask: Tensor) -> tuple[int, ...]:
    return tuple(int(i) for i in torch.nonzero(mask)[0])


def gaussian_kl_loss(
    depth: Tensor, mean: Tensor, sigma: Tensor, mask: Tensor | None = None
) -> Tensor:
    """Loss that trains a depth standard-deviation head (Section 3.2, "Direct Modeling").

    ``L = mean over valid pixels of (d - d̂)² / (2 σ̂²) + log σ̂``: the KL divergence from a
    Dirac delta at the true depth ``d`` to ``N(d̂, σ̂²)``, up to a constant. A pixel is valid
    where ``depth`` is finite and positive (sparse LiDAR ground truth marks missing depth with
    0) and, if given, ``mask`` is True.

    Parameters
    ----------
    depth : Tensor
        Ground-truth depth, any shape.
    mean, sigma : Tensor
        Predicted depth and standard deviation, same shape as ``depth``; ``sigma`` must be
        positive and finite, and ``mean`` finite, on valid pixels.
    mask : Tensor of bool, optional
        Extra validity mask, same shape.

    Returns
    -------
    Tensor
        0-d loss. With no valid pixel it is 0 (still connected to ``mean`` and ``sigma``
        so that ``backward`` works and gives zero gradients).

    Examples
    --------
    >>> import torch
    >>> depth = torch.tensor([2.0, 0.0, 4.0])  # the 0 means "no ground truth"
    >>> mean = torch.tensor([1.0, 9.0, 4.0])
    >>> sigma = torch.tensor([1.0, 1.0, 2.0])
    >>> round(float(gaussian_kl_loss(depth, mean, sigma)), 4)  # ((1/2 + 0) + (0 + log 2)) / 2
    0.5966
    """
    for name, value in (("depth", depth), ("mean", mean), ("sigma", sigma)):
        if not isinstance(value, Tensor):
            raise TypeError(f"{name}: expected a torch.Tensor, got {type(value).__name__}")
        if not value.is_floating_point():
            raise TypeError(f"{name}: expected a floating-point tensor, got {value.dtype}")
    for name, value in (("mean", mean), ("sigma", sigma)):
        if value.shape != depth.shape:
            raise ValueError(
                f"{name}: shape {tuple(value.shape)} does not match depth shape "
                f"{tuple(depth.shape)}"
            )
    valid = torch.isfinite(depth) & (depth > 0)
    if mask is not None:
        if not isinstance(mask, Tensor) or mask.dtype != torch.bool:
            raise TypeError("mask: expected a bool torch.Tensor")
        if mask.shape != depth.shape:
            raise ValueError(
                f"mask: shape {tuple(mask.shape)} does not match depth shape {tuple(depth.shape)}"
            )
        valid = valid & mask
    if not bool(valid.any()):
        return (torch.where(valid, mean, 0).sum() + torch.where(valid, sigma, 1).sum()) * 0.0
    target, estimate, spread = depth[valid], mean[valid], sigma[valid]
    bad_sigma = ~(torch.isfinite(spread) & (spread > 0))
    if bool(bad_sigma.any()):
        position = _first_position(valid & ~(torch.isfinite(sigma) & (sigma > 0)))
        raise ValueError(
            f"sigma: value {float(sigma[position])} at index {position} is not positive and finite"
        )
    if not bool(torch.isfinite(estimate).all()):
        position = _first_position(valid & ~torch.isfinite(mean))
        raise ValueError(f"mean: non-finite value {float(mean[position])} at index {position}")
    return ((target - estimate).square() / (2.0 * spread.square()) + spread.log()).mean()
