"""A small camera-based occupancy network in the VoxFormer spirit, with optional Depth-UP.

Per frame: a tiny 2D CNN turns the image into features F_I (with PSS, the depth features F_D
of ``DepthFeatureEncoder`` on (d̂, σ̂) are concatenated by ``fuse_depth_features``); every
voxel centre samples them bilinearly at its pixel (zeros outside the image). A 3D U-Net-like
head reads the voxelized depth (the binary grid of d̂, or with PGC the probabilistic grid of
(d̂, σ̂)), the sampled features and two position channels, and outputs ``(K, X, Y, Z)`` logits.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional

from hcp.demo.config import CLASS_WEIGHTINGS, QUERY_MODES
from hcp.demo.data import DEPTH_SCALE, FrameSet, VoxelProjection
from hcp.depth_up import DepthFeatureEncoder, fuse_depth_features

__all__ = ["OccupancyNetwork", "class_weights", "train_occupancy", "predict_probabilities"]


class _ImageEncoder(nn.Module):
    """Three 3 x 3 convolutions, the first with stride 2: F_I at half the image resolution.

    Half resolution is still finer than the voxels (a 0.8 m voxel at 20 m spans about four
    pixels of the 155 x 47 image) and makes the 2D part four times cheaper.
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.layers = nn.Sequential(
            nn.Conv2d(3, channels, 3, stride=2, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(channels, channels, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(channels, channels, 3, padding=1),
        )

    def forward(self, image: Tensor) -> Tensor:
        return self.layers(image)


class _Head3D(nn.Module):
    """Stride-2 levels down and back up, a full-resolution skip, a 1 x 1 x 1 classifier MLP.

    With ``levels=2`` (the default) the heavy 3 x 3 x 3 convolutions run at 1/2 and 1/4
    resolution so that a 128 x 128 x 16 grid trains in a fraction of a second per frame on two
    CPU cores; ``levels=1`` stops at 1/2 and ``levels=0`` runs one 3 x 3 x 3 convolution at
    full resolution, each a smaller receptive field (about 23, 9 and 3 voxels across): the less
    the head sees around a voxel, the less of the scene it can complete beyond what the depth
    and the image show it there. Batch normalization after every convolution keeps the few
    hundred training steps well conditioned.
    """

    def __init__(self, in_channels: int, hidden: int, n_classes: int, levels: int = 2) -> None:
        super().__init__()
        wide = 2 * hidden
        self.levels = levels

        def unit(conv: nn.Module, channels: int) -> nn.Sequential:
            return nn.Sequential(conv, nn.BatchNorm3d(channels), nn.ReLU(inplace=True))

        self.inputs = nn.BatchNorm3d(in_channels)
        if levels == 0:
            self.block0 = unit(nn.Conv3d(in_channels, hidden, 3, padding=1), hidden)
        else:
            self.down1 = unit(nn.Conv3d(in_channels, hidden, 2, stride=2), hidden)
            self.block1 = unit(nn.Conv3d(hidden, hidden, 3, padding=1), hidden)
        if levels == 2:
            self.down2 = unit(nn.Conv3d(hidden, wide, 2, stride=2), wide)
            self.block2 = nn.Sequential(unit(nn.Conv3d(wide, wide, 3, padding=1), wide),
                                        unit(nn.Conv3d(wide, wide, 3, padding=1), wide))
            self.up2 = unit(nn.ConvTranspose3d(wide, hidden, 2, stride=2), hidden)
        if levels >= 1:
            self.block3 = unit(nn.Conv3d(hidden, hidden, 3, padding=1), hidden)
            self.up1 = unit(nn.ConvTranspose3d(hidden, hidden, 2, stride=2), hidden)
        # A nonlinear per-voxel layer at full resolution: "occupied here" AND "looks like
        # class c at this pixel" is not linear in the inputs.
        self.classifier = nn.Sequential(
            unit(nn.Conv3d(hidden + in_channels, hidden, 1), hidden),
            nn.Conv3d(hidden, n_classes, 1),
        )

    def forward(self, volume: Tensor) -> Tensor:
        volume = self.inputs(volume)
        if self.levels == 0:
            full = self.block0(volume)
        else:
            half = self.block1(self.down1(volume))
            if self.levels == 2:
                half = self.up2(self.block2(self.down2(half))) + half
            full = self.up1(self.block3(half))
        return self.classifier(torch.cat([full, volume], 1))


class OccupancyNetwork(nn.Module):
    """Camera-based semantic occupancy network; ``pgc`` / ``pss`` switch on Depth-UP's parts.

    Parameters
    ----------
    projection : VoxelProjection
        Voxel-centre pixels and position channels of the fixed camera and grid.
    n_classes : int
        K, the empty class included.
    image_channels, depth_channels, hidden_channels : int
        Widths of F_I, F_D (PSS only) and the 3D head.
    depth_base_channels : int
        Width of the first stage of the PSS depth encoder (``DepthFeatureEncoder``'s
        ``base_channels``; the stages have 1, 2, 4 and 8 times as many).
    pgc : bool
        The caller feeds the probabilistic grid instead of the binary one (the network itself
        is the same; the flag is recorded for reports).
    pss : bool
        Encode (d̂, σ̂) with ``DepthFeatureEncoder`` and concatenate F_D with F_I.

    Examples
    --------
    >>> from hcp.demo.config import TrainConfig
    >>> from hcp.demo.data import voxel_projection
    >>> _ = torch.manual_seed(0)
    >>> projection = voxel_projection(TrainConfig(downscale=16))
    >>> net = OccupancyNetwork(projection, 20, 4, 2, 4, pgc=True, pss=True)
    >>> logits = net(torch.rand(1, 3, 24, 78), torch.rand(1, 64, 64, 8),
    ...              torch.rand(1, 24, 78) * 30, torch.rand(1, 24, 78))
    >>> tuple(logits.shape)
    (1, 20, 64, 64, 8)
    """

    def __init__(self, projection: VoxelProjection, n_classes: int, image_channels: int,
                 depth_channels: int, hidden_channels: int, *, pgc: bool, pss: bool,
                 depth_base_channels: int = 8, queries: str = "dense",
                 proposal_radius: int = 1, position_channels: bool = True,
                 head_levels: int = 2) -> None:
        super().__init__()
        if queries not in QUERY_MODES:
            raise ValueError(f"queries: expected one of {list(QUERY_MODES)}, got {queries!r}")
        if isinstance(proposal_radius, bool) or not isinstance(proposal_radius, int) or (
                proposal_radius < 0):
            raise ValueError(f"proposal_radius: expected an int >= 0, got {proposal_radius!r}")
        self.pgc = bool(pgc)
        self.pss = bool(pss)
        self.queries = queries
        self.proposal_radius = int(proposal_radius)
        if not isinstance(position_channels, bool):
            raise ValueError(f"position_channels: expected True or False, got "
                             f"{position_channels!r}")
        self.position_channels = position_channels
        self.grid_shape = projection.grid_shape
        self.register_buffer("sample_grid", projection.sample_grid, persistent=False)
        self.register_buffer("in_view", projection.in_view.to(torch.float32), persistent=False)
        self.register_buffer("position", projection.position, persistent=False)
        self.image_encoder = _ImageEncoder(image_channels)
        feature_channels = image_channels
        if self.pss:
            self.depth_encoder = DepthFeatureEncoder(
                in_channels=2, base_channels=depth_base_channels, out_channels=depth_channels,
                output_stride=4)
            feature_channels += depth_channels
        if queries == "depth":
            # The learned feature of a voxel no depth proposal reaches (VoxFormer's mask token).
            self.mask_token = nn.Parameter(torch.zeros(feature_channels))
        # occupancy grid (1) + sampled features + position (2)
        if isinstance(head_levels, bool) or head_levels not in (0, 1, 2):
            raise ValueError(f"head_levels: expected 0, 1 or 2, got {head_levels!r}")
        self.head = _Head3D(1 + feature_channels + 2 * self.position_channels, hidden_channels,
                            n_classes, levels=head_levels)

    def query_mask(self, grid: Tensor) -> Tensor:
        """How much each voxel queries the image, ``(B, 1, X, Y, Z)`` from a ``(B, X, Y, Z)`` grid.

        With ``queries="depth"``: the largest grid value within ``proposal_radius`` voxels
        (a cube, Chebyshev distance), so 1 on and near the voxelized depth of the binary grid,
        and the probabilistic grid's soft occupancy spread the same way with PGC. With
        ``"dense"``: 1 everywhere.

        Examples
        --------
        >>> from hcp.demo.config import TrainConfig
        >>> from hcp.demo.data import voxel_projection
        >>> projection = voxel_projection(TrainConfig(downscale=16))
        >>> net = OccupancyNetwork(projection, 20, 4, 2, 4, pgc=False, pss=False,
        ...                        queries="depth", proposal_radius=1)
        >>> grid = torch.zeros(1, 64, 64, 8)
        >>> grid[0, 10, 10, 3] = 1.0
        >>> int(net.query_mask(grid).sum())
        27
        """
        if self.queries == "dense":
            return torch.ones_like(grid[:, None])
        radius = self.proposal_radius
        if radius == 0:
            return grid[:, None]
        return functional.max_pool3d(grid[:, None], 2 * radius + 1, stride=1, padding=radius)

    def forward(self, image: Tensor, grid: Tensor, depth_hat: Tensor, sigma_hat: Tensor,
                crop: tuple[int, int, int, int] | None = None) -> Tensor:
        """Logits ``(B, K, X, Y, Z)`` from images, voxel grids and the (d̂, σ̂) maps.

        ``crop = (x0, x1, y0, y1)`` evaluates only that part of the volume (``grid`` is then
        the cropped grid); the head is fully convolutional, so training on crops and
        predicting on the whole volume use the same weights.
        """
        features = self.image_encoder(image)
        if self.pss:
            maps = torch.stack([depth_hat / DEPTH_SCALE, sigma_hat], 1)
            features = fuse_depth_features(features, self.depth_encoder(maps))
        batch = image.shape[0]
        shape = self.grid_shape
        sample_grid = self.sample_grid.reshape(*shape, 2)
        in_view = self.in_view.reshape(shape)
        position = self.position
        if crop is not None:
            x0, x1, y0, y1 = crop
            sample_grid = sample_grid[x0:x1, y0:y1]
            in_view = in_view[x0:x1, y0:y1]
            position = position[:, x0:x1, y0:y1]
            shape = (x1 - x0, y1 - y0, shape[2])
        sampled = functional.grid_sample(
            features, sample_grid.reshape(1, 1, -1, 2).expand(batch, -1, -1, -1),
            mode="bilinear", padding_mode="zeros", align_corners=True,
        )[:, :, 0] * in_view.reshape(-1)  # (B, C, V); voxels outside the image get zeros
        sampled = sampled.reshape(batch, -1, *shape)
        if self.queries == "depth":
            proposal = self.query_mask(grid)
            token = self.mask_token.reshape(1, -1, 1, 1, 1)
            sampled = proposal * sampled + (1 - proposal) * token
        parts = [grid[:, None], sampled]
        if self.position_channels:
            parts.append(position.expand(batch, -1, -1, -1, -1))
        return self.head(torch.cat(parts, 1))


#: Largest weight of the "inverse-sqrt" rule (classes absent from the labels get it too).
MAX_CLASS_WEIGHT = 50.0

#: Largest weight of the "inverse-frequency" rule (absent classes get it too).
MAX_INVERSE_FREQUENCY_WEIGHT = 200.0


def class_weights(labels: np.ndarray, n_classes: int, rule: str = "inverse-sqrt",
                  empty_weight: float = 1.0) -> Tensor:
    """Cross-entropy weights from the class counts of the seen voxels (255 not counted).

    ``"inverse-sqrt"``: ``w_c = min(sqrt(n_max / n_c), 50)``, where ``n_max`` is the count
    of the most frequent class (the empty one, weight 1) and a class with no voxel gets the
    cap. ``"inverse-frequency"``: ``w_c = min(n_max / n_c, 200)``, the same with the square
    root left out (rare classes pull much harder). ``"inverse-log"``: ``w_c = 1 / log(n_c +
    e)`` (MonoScene-like). The log rule barely separates a class of 10^4 voxels from one of
    10^6, so a small network trained with it predicts the ground layer and nothing above it;
    the square root lets the rare classes pull the argmax (lower precision, much higher recall
    and mIoU, see docs/demo.md). ``empty_weight`` then multiplies the empty class's (class 0)
    weight: above 1 the network says "occupied" less often (precision up, recall down).

    Examples
    --------
    >>> labels = np.array([0] * 100 + [1] * 4 + [255])
    >>> [round(w, 3) for w in class_weights(labels, 3).tolist()]
    [1.0, 5.0, 50.0]
    >>> [round(w, 3) for w in class_weights(labels, 3, "inverse-frequency", 2.0).tolist()]
    [2.0, 25.0, 200.0]
    >>> [round(w, 3) for w in class_weights(labels, 3, "inverse-log").tolist()]
    [0.216, 0.525, 1.0]
    """
    if rule not in CLASS_WEIGHTINGS:
        raise ValueError(f"rule: expected one of {list(CLASS_WEIGHTINGS)}, got {rule!r}")
    if isinstance(empty_weight, bool) or not (isinstance(empty_weight, int | float)
                                              and math.isfinite(empty_weight)
                                              and empty_weight > 0):
        raise ValueError(f"empty_weight: expected a positive finite number, got "
                         f"{empty_weight!r}")
    seen = labels[labels != 255].astype(np.int64)
    counts = np.bincount(seen, minlength=n_classes)[:n_classes].astype(np.float64)
    if rule == "inverse-log":
        weights = 1.0 / np.log(counts + math.e)
    else:
        with np.errstate(divide="ignore"):
            ratio = counts.max() / counts
        weights = (np.minimum(ratio, MAX_INVERSE_FREQUENCY_WEIGHT) if rule == "inverse-frequency"
                   else np.minimum(np.sqrt(ratio), MAX_CLASS_WEIGHT))
    weights[0] *= float(empty_weight)
    return torch.from_numpy(weights).to(torch.float32)


def train_occupancy(net: OccupancyNetwork, frames: FrameSet, grids: Tensor, sigma_hat: Tensor,
                    weights: Tensor, *, steps: int, batch: int, crop_size: int, lr: float,
                    weight_decay: float, seed: int, report=None) -> list[float]:
    """Train with class-weighted cross-entropy (255 ignored), AdamW and a cosine schedule.

    Each step takes ``batch`` frames and one ``crop_size`` x ``crop_size`` column of their
    volumes (all heights), drawn from ``seed``, so every variant of one seed sees the same
    frames and crops in the same order. Crops keep a step cheap on a CPU; a batch of several
    frames also lets torch use its fast 3D convolution (for one small input it falls back to
    a much slower one). ``report(step, loss)``, if given, is called after every step.
    Returns the loss of every step.
    """
    x_size, y_size, _ = net.grid_shape
    if crop_size % 4 or crop_size > min(x_size, y_size):
        raise ValueError(f"crop_size: {crop_size} must be a multiple of 4 and fit the grid")
    generator = torch.Generator().manual_seed(seed)
    draws = steps * batch
    frame_order = torch.cat([torch.randperm(len(frames), generator=generator)
                             for _ in range(-(-draws // len(frames)))])[:draws]
    frame_order = frame_order.reshape(steps, batch)
    corners = torch.randint(0, (min(x_size, y_size) - crop_size) // 4 + 1, (steps, 2),
                            generator=generator) * 4
    optimizer = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=weight_decay,
                                  foreach=True)
    schedule = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: 0.5 * (1 + math.cos(math.pi * min(step, steps) / steps)))
    labels = torch.from_numpy(frames.labels)
    history: list[float] = []
    net.train()
    for step in range(steps):
        index = frame_order[step]
        x0, y0 = (int(c) for c in corners[step])
        crop = (x0, x0 + crop_size, y0, y0 + crop_size)
        logits = net(frames.images[index], grids[index, x0:crop[1], y0:crop[3]],
                     frames.depth_hat[index], sigma_hat[index], crop=crop)
        target = labels[index, x0:crop[1], y0:crop[3]].to(torch.int64)
        if bool((target == 255).all()):
            loss = logits.sum() * 0.0  # nothing labelled in this crop
        else:
            loss = functional.cross_entropy(logits, target, weight=weights, ignore_index=255)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(net.parameters(), 5.0)
        optimizer.step()
        schedule.step()
        history.append(float(loss.detach()))
        if report is not None:
            report(step, history[-1])
    net.eval()
    return history


def predict_probabilities(net: OccupancyNetwork, frames: FrameSet, grids: Tensor,
                          sigma_hat: Tensor, frame: int) -> np.ndarray:
    """Softmax probabilities ``(K, X, Y, Z)`` float32 of one frame."""
    net.eval()
    index = torch.tensor([frame])
    with torch.no_grad():
        logits = net(frames.images[index], grids[index], frames.depth_hat[index],
                     sigma_hat[index])
        return torch.softmax(logits[0], 0).numpy()
