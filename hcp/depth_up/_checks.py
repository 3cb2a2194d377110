"""Argument validation shared by the Depth-UP modules (camera, grid and depth-map inputs)."""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

_FLOAT_DTYPES = (torch.float32, torch.float64)


def check_depth_maps(name: str, value: Any) -> tuple[Tensor, bool]:
    """Return ``value`` as a ``(B, H, W)`` floating tensor and whether it was batched."""
    if not isinstance(value, Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(value).__name__}")
    if value.dtype not in _FLOAT_DTYPES:
        raise TypeError(f"{name}: expected dtype float32 or float64, got {value.dtype}")
    if value.ndim == 2:
        return value.unsqueeze(0), False
    if value.ndim == 3:
        return value, True
    raise ValueError(f"{name}: expected shape (H, W) or (B, H, W), got {tuple(value.shape)}")


def check_same_maps(name_a: str, a: Tensor, name_b: str, b: Tensor) -> None:
    """Raise unless two depth-like maps agree in shape, dtype and device."""
    if a.shape != b.shape:
        raise ValueError(
            f"{name_b}: shape {tuple(b.shape)} does not match {name_a} shape {tuple(a.shape)}"
        )
    if a.dtype != b.dtype:
        raise TypeError(f"{name_b}: dtype {b.dtype} does not match {name_a} dtype {a.dtype}")
    if a.device != b.device:
        raise ValueError(f"{name_b}: device {b.device} does not match {name_a} device {a.device}")


def check_grid_shape(grid_shape: Any) -> tuple[int, int, int]:
    """Return ``grid_shape`` as three positive Python ints."""
    if isinstance(grid_shape, Tensor):
        grid_shape = grid_shape.tolist()
    if not isinstance(grid_shape, Sequence) or isinstance(grid_shape, str):
        raise ValueError(f"grid_shape: expected 3 positive integers, got {grid_shape!r}")
    if len(grid_shape) != 3:
        raise ValueError(f"grid_shape: expected 3 positive integers, got {len(grid_shape)} values")
    dims = []
    for position, size in enumerate(grid_shape):
        if isinstance(size, bool) or not isinstance(size, numbers.Integral) or size <= 0:
            raise ValueError(
                f"grid_shape: value {size!r} at index {position} is not a positive integer"
            )
        dims.append(int(size))
    return dims[0], dims[1], dims[2]


def check_voxel_size(voxel_size: Any) -> float:
    """Return ``voxel_size`` (metres) as a positive finite float."""
    if isinstance(voxel_size, Tensor) and voxel_size.numel() == 1:
        voxel_size = voxel_size.item()
    if isinstance(voxel_size, bool) or not isinstance(voxel_size, numbers.Real):
        raise ValueError(f"voxel_size: expected a positive number, got {voxel_size!r}")
    size = float(voxel_size)
    if not math.isfinite(size) or size <= 0:
        raise ValueError(f"voxel_size: expected a positive finite number, got {size}")
    return size


def check_truncate(truncate: Any) -> float:
    """Return the truncation half-width ``k`` (in standard deviations) as a positive float."""
    if isinstance(truncate, bool) or not isinstance(truncate, numbers.Real):
        raise ValueError(f"truncate: expected a positive number, got {truncate!r}")
    k = float(truncate)
    if not math.isfinite(k) or k <= 0:
        raise ValueError(f"truncate: expected a positive finite number, got {k}")
    return k


def _as_tensor(name: str, value: Any, dtype: torch.dtype, device: torch.device) -> Tensor:
    try:
        tensor = torch.as_tensor(value, dtype=dtype, device=device)
    except (TypeError, ValueError, RuntimeError) as error:
        raise ValueError(f"{name}: cannot be read as a numeric tensor ({error})") from None
    if not torch.isfinite(tensor).all():
        raise ValueError(f"{name}: contains non-finite values")
    return tensor


def check_origin(origin: Any, dtype: torch.dtype, device: torch.device) -> Tensor:
    """Return the grid's minimum corner as a ``(3,)`` tensor."""
    tensor = _as_tensor("origin", origin, dtype, device)
    if tensor.shape != (3,):
        raise ValueError(f"origin: expected 3 coordinates, got shape {tuple(tensor.shape)}")
    return tensor


def check_intrinsics(
    intrinsics: Any, batch: int, dtype: torch.dtype, device: torch.device
) -> Tensor:
    """Return pinhole intrinsics as a ``(batch, 4)`` tensor of ``(fx, fy, cx, cy)``.

    Accepted: ``(4,)``, a 3x3 ``K`` (no skew), or per-frame ``(B, 4)`` / ``(B, 3, 3)``.
    """
    tensor = _as_tensor("intrinsics", intrinsics, dtype, device)
    if tensor.shape[-2:] == (3, 3) and tensor.ndim in (2, 3):
        matrices = tensor.reshape(-1, 3, 3)
        expected_rest = matrices.new_tensor([0.0, 0.0, 0.0, 1.0])
        rest = torch.stack(
            [matrices[:, 0, 1], matrices[:, 1, 0], matrices[:, 2, 0], matrices[:, 2, 2]], 1
        )
        bad = ~torch.isclose(rest, expected_rest.expand_as(rest)).all(1)
        if bad.any():
            frame = int(torch.nonzero(bad)[0])
            raise ValueError(
                f"intrinsics: matrix {frame} is not [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]"
            )
        tensor = torch.stack(
            [matrices[:, 0, 0], matrices[:, 1, 1], matrices[:, 0, 2], matrices[:, 1, 2]], 1
        )
    elif tensor.shape == (4,):
        tensor = tensor.unsqueeze(0)
    elif not (tensor.ndim == 2 and tensor.shape[1] == 4):
        raise ValueError(
            "intrinsics: expected (fx, fy, cx, cy), a 3x3 K, (B, 4) or (B, 3, 3), "
            f"got shape {tuple(tensor.shape)}"
        )
    return _broadcast_frames("intrinsics", tensor, batch, check_focal=True)


def check_cam_to_grid(
    cam_to_grid: Any, batch: int, dtype: torch.dtype, device: torch.device
) -> Tensor:
    """Return camera-to-grid transforms as ``(batch, 4, 4)``, last row ``[0, 0, 0, 1]``."""
    tensor = _as_tensor("cam_to_grid", cam_to_grid, dtype, device)
    if tensor.shape == (4, 4):
        tensor = tensor.unsqueeze(0)
    elif not (tensor.ndim == 3 and tensor.shape[1:] == (4, 4)):
        raise ValueError(f"cam_to_grid: expected (4, 4) or (B, 4, 4), got {tuple(tensor.shape)}")
    last_row = tensor.new_tensor([0.0, 0.0, 0.0, 1.0])
    bad = ~torch.isclose(tensor[:, 3], last_row.expand(tensor.shape[0], 4)).all(1)
    if bad.any():
        frame = int(torch.nonzero(bad)[0])
        raise ValueError(f"cam_to_grid: matrix {frame} has last row != [0, 0, 0, 1]")
    return _broadcast_frames("cam_to_grid", tensor, batch, check_focal=False)


def _broadcast_frames(name: str, tensor: Tensor, batch: int, check_focal: bool) -> Tensor:
    if tensor.shape[0] == 1 and batch != 1:
        tensor = tensor.expand(batch, *tensor.shape[1:])
    elif tensor.shape[0] != batch:
        raise ValueError(f"{name}: {tensor.shape[0]} frames given for a batch of {batch}")
    if check_focal:
        bad = tensor[:, :2] == 0
        if bad.any():
            frame, column = (int(i) for i in torch.nonzero(bad)[0])
            raise ValueError(
                f"intrinsics: focal length {'fx' if column == 0 else 'fy'} of frame {frame} is 0"
            )
    return tensor
