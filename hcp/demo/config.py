"""The demo's settings: one frozen record, with the default and the ``--quick`` presets."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

__all__ = ["DemoConfig", "default_config", "quick_config", "VARIANTS", "RARE_CLASSES"]

# The four occupancy networks of the ablation: (name, uses PGC, uses PSS). "base" is the
# VoxFormer-like baseline; "depth-up" is the full method (both propagations).
VARIANTS: tuple[tuple[str, bool, bool], ...] = (
    ("base", False, False),
    ("pgc", True, False),
    ("pss", False, True),
    ("depth-up", True, True),
)

# Person and bicyclist, the paper's safety-critical rare classes (SemanticKITTI learning map).
RARE_CLASSES: tuple[int, ...] = (6, 7)


@dataclass(frozen=True)
class DemoConfig:
    """Everything that decides the demo's numbers (the seed included).

    Attributes
    ----------
    seed : int
        Seeds the scenes, network initialisation and the order of training frames.
    voxel_size : float
        Grid resolution in metres (0.4 gives 128 x 128 x 16, 0.8 gives 64 x 64 x 8).
    downscale : float
        Camera downscale of the KITTI camera (8 gives 155 x 47 pixels).
    n_train, n_val : int
        Training and validation frames (scenes); validation is split into calibration and
        test by scene.
    calibration_fraction : float
        Share of the validation scenes used for calibration (the paper: 30 %).
    std_head_epochs, std_head_batch, std_head_lr : int, int, float
        Training of the σ̂ head (KL loss).
    steps, crop_size, lr, weight_decay : int, int, float, float
        Training of each occupancy network: ``steps`` AdamW steps (cosine schedule), each on
        one frame and one ``crop_size`` x ``crop_size`` column of its volume.
    image_channels, depth_channels, hidden_channels : int
        Widths of the 2D image encoder (F_I), the PSS depth encoder (F_D) and the 3D head.
    scale : float
        λ of the per-class targets in Table 2 (``α_y = λ × argmax error``).
    scales : tuple of float
        λ values of the Figure 5 sweep.
    recall_targets : tuple of float
        Occupied-recall targets of the Figure 4 sweep (``occupied_alpha = 1 - target``).
    occupied_alpha_rule : float or str
        The rare classes' occupied α of HCP: a number in (0, 1) (default 0.1, the estimator's
        default), or ``"even"`` for the split ``1 - α_o = sqrt(1 - α_y)`` — which, under the λ
        protocol, gives rare classes the network gets wrong a large α_o and a narrow gate.
    epsilon : float
        ε of the KL geometric score.
    threads : int
        torch CPU threads while the demo runs (numbers are reproducible for a fixed count).

    Examples
    --------
    >>> quick_config(seed=3).seed, quick_config().voxel_size
    (3, 0.8)
    """

    seed: int = 0
    voxel_size: float = 0.4
    downscale: float = 8.0
    n_train: int = 32
    n_val: int = 24
    calibration_fraction: float = 0.3
    std_head_epochs: int = 30
    std_head_batch: int = 8
    std_head_lr: float = 3e-3
    steps: int = 400
    crop_size: int = 64
    lr: float = 1e-2
    weight_decay: float = 0.01
    image_channels: int = 16
    depth_channels: int = 8
    hidden_channels: int = 24
    scale: float = 0.86
    scales: tuple[float, ...] = (0.86, 0.89, 0.92, 0.95, 0.98)
    recall_targets: tuple[float, ...] = (0.2, 0.3, 0.4, 0.5, 0.6)
    occupied_alpha_rule: float | str = 0.1
    epsilon: float = 1e-3
    threads: int = 2
    quick: bool = False

    def __post_init__(self) -> None:
        positive = ("n_train", "std_head_epochs", "std_head_batch", "steps", "image_channels",
                    "depth_channels", "hidden_channels", "threads")
        for name in positive:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected a positive integer, got {value!r}")
        if isinstance(self.n_val, bool) or not isinstance(self.n_val, int) or self.n_val < 2:
            raise ValueError(f"n_val: expected at least 2 validation scenes, got {self.n_val!r}")
        n_cal = int(round(self.calibration_fraction * self.n_val))
        if not 0 < n_cal < self.n_val:
            raise ValueError(
                f"calibration_fraction: {self.calibration_fraction} of {self.n_val} validation "
                "scenes leaves no calibration or no test scene")
        if self.crop_size < 4 or self.crop_size % 4:
            raise ValueError(f"crop_size: expected a positive multiple of 4, got {self.crop_size}")
        for name in ("scale", "lr", "std_head_lr", "epsilon"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0) or (name == "scale" and value >= 1):
                raise ValueError(f"{name}: value {value!r} is out of range")
        for name, values in (("scales", self.scales), ("recall_targets", self.recall_targets)):
            for position, value in enumerate(values):
                if not 0 < value < 1:
                    raise ValueError(f"{name}: value {value} at index {position} is outside (0, 1)")
        rule = self.occupied_alpha_rule
        if rule != "even" and not (isinstance(rule, float | int) and 0 < rule < 1):
            raise ValueError(
                f"occupied_alpha_rule: expected 'even' or a number in (0, 1), got {rule!r}")

    def replace(self, **changes) -> DemoConfig:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict:
        """The settings as a plain dict (for the report)."""
        return dataclasses.asdict(self)


def default_config(seed: int = 0) -> DemoConfig:
    """The full demo: 0.4 m voxels (128 x 128 x 16), 155 x 47 images, a few minutes on 2 cores."""
    return DemoConfig(seed=seed)


def quick_config(seed: int = 0) -> DemoConfig:
    """The ``--quick`` demo: 0.8 m voxels (64 x 64 x 8), fewer frames, well under a minute."""
    return DemoConfig(
        seed=seed, voxel_size=0.8, downscale=8.0, n_train=16, n_val=20, std_head_epochs=20,
        std_head_batch=16, steps=150, crop_size=32, image_channels=12, depth_channels=6,
        hidden_channels=16, quick=True,
    )
