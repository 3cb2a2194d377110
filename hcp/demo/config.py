"""The demo's settings: how the shipped networks were trained, and how the demo evaluates them.

Two frozen records. ``TrainConfig`` decides the weights (grid, camera, training scenes,
network widths, optimizer, seeds); it is stored in ``weights.json`` beside the ``.pt`` files,
so a demo run always knows the world its networks were trained for. :class:`DemoConfig`
decides the evaluation (validation scenes, the conformal protocol, the sweeps, threads).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

__all__ = [
    "TrainConfig",
    "DemoConfig",
    "default_config",
    "quick_config",
    "VARIANTS",
    "FAMILIES",
    "family_config",
    "CLASS_WEIGHTINGS",
    "RARE_CLASSES",
    "RANGES",
]

# The four occupancy networks of the ablation: (name, uses PGC, uses PSS). "base" is the
# VoxFormer-like baseline; "depth-up" is the full method (both propagations).
VARIANTS: tuple[tuple[str, bool, bool], ...] = (
    ("base", False, False),
    ("pgc", True, False),
    ("pss", False, True),
    ("depth-up", True, True),
)

VARIANT_NAMES: tuple[str, ...] = tuple(name for name, _, _ in VARIANTS)

#: Network families trained by ``hcp demo train``: family name -> TrainConfig overrides.
#: "default" is the demo's own family (all four variants). "voxformer-like" aims at VoxFormer's
#: error profile on SemanticKITTI (base IoU 44, mIoU 13, precision 62, recall 60) by honest
#: means only (docs/demo.md, "Network families"), all on the network and its depth input: the
#: image reaches only the voxels the depth puts points in (VoxFormer's depth-based query
#: proposals, radius 0; the others get a learned mask token, told apart by the two position
#: channels as VoxFormer's by their positional embeddings), a 3D head of one full-resolution
#: 3 x 3 x 3 convolution (no scene completion beyond its neighbours),
#: 1000 steps (0.4 of the default budget), and a frozen depth model with 12 times the world's
#: stereo disparity noise and bias (a monocular-like depth network, abs-rel error 0.16 against
#: 0.045); only base and Depth-UP. Its geometry is then the depth's, as VoxFormer's is.
FAMILIES: dict[str, dict] = {
    "default": {},
    "voxformer-like": {
        "variants": ("base", "depth-up"),
        "steps": 1000,
        "queries": "depth",
        "proposal_radius": 0,
        "head_levels": 0,
        "depth_error_scale": 12.0,
    },
}

#: The error profile a family aims at: family -> {Table 1 metric: (target %, tolerance %)}.
#: VoxFormer's base numbers on SemanticKITTI's validation set with the tolerances of the
#: issue that asked for the family; the report says which metrics land inside.
REFERENCE_PROFILES: dict[str, dict[str, tuple[float, float]]] = {
    "voxformer-like": {"IoU": (44.0, 8.0), "mIoU": (13.0, 6.0), "Precision": (62.0, 12.0),
                       "Recall": (60.0, 12.0)},
}

# Class-weighting rules of the occupancy networks' cross-entropy (TrainConfig.class_weighting;
# hcp.demo.network.class_weights implements them).
CLASS_WEIGHTINGS: tuple[str, ...] = ("inverse-sqrt", "inverse-frequency", "inverse-log")

#: How voxels query the image features (``queries`` of the occupancy network):
#: ``"dense"``, every voxel in view samples them; ``"depth"``, only voxels within one voxel
#: of the voxelized depth do (VoxFormer's depth-based query proposals), the others get a
#: learned mask token.
QUERY_MODES: tuple[str, ...] = ("dense", "depth")

# Person and bicyclist, the paper's safety-critical rare classes (SemanticKITTI learning map).
RARE_CLASSES: tuple[int, ...] = (6, 7)

# VoxFormer's evaluation ranges (metres ahead; the lateral band has the same width).
RANGES: tuple[float, ...] = (12.8, 25.6, 51.2)


def _positive_ints(record, names: tuple[str, ...]) -> None:
    for name in names:
        value = getattr(record, name)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name}: expected a positive integer, got {value!r}")


def _positive_floats(record, names: tuple[str, ...]) -> None:
    for name in names:
        value = getattr(record, name)
        if isinstance(value, bool) or not isinstance(value, int | float) or not (
                math.isfinite(value) and value > 0):
            raise ValueError(f"{name}: expected a positive finite number, got {value!r}")


@dataclass(frozen=True)
class TrainConfig:
    """Everything that decides the trained networks (``hcp demo train``).

    Attributes
    ----------
    data_seed : int
        Seeds the training scenes (the same for every training seed, so the spread over
        ``seeds`` is the spread of training alone) and the validation scenes of the demo.
    seeds : tuple of int
        Training seeds: each seeds the initialisation and the order of frames and crops of
        all four occupancy networks. The σ̂ head is trained once, with the first seed.
    voxel_size : float
        Grid resolution in metres (0.8 gives 64 x 64 x 8 over SemanticKITTI's 51.2 x 51.2 x
        6.4 m volume).
    downscale : float
        Camera downscale of the KITTI camera (8 gives 155 x 47 pixels).
    n_train : int
        Training scenes.
    std_head_epochs, std_head_batch, std_head_lr : int, int, float
        Training of the σ̂ head (Gaussian KL loss).
    steps, batch, crop_size, lr, weight_decay : int, int, int, float, float
        Training of each occupancy network: ``steps`` AdamW steps (cosine schedule), each on
        ``batch`` frames and one ``crop_size`` x ``crop_size`` column (all heights) of their
        volumes.
    class_weighting : str
        The cross-entropy's class weights: ``"inverse-sqrt"`` (default),
        ``"inverse-frequency"`` or ``"inverse-log"`` (see
        :func:`hcp.demo.network.class_weights`).
    empty_weight : float
        Multiplies the empty class's cross-entropy weight (1: the rule's own weight).
    image_channels, depth_channels, hidden_channels : int
        Widths of the 2D image encoder (F_I), the PSS depth encoder (F_D) and the 3D head.
    depth_base_channels : int
        Width of the PSS depth encoder's first stage (ResNet-18's is 64).
    queries : str
        How voxels query the image features (``QUERY_MODES``): ``"dense"`` (every voxel
        in view) or ``"depth"`` (only voxels within ``proposal_radius`` of the voxelized
        depth, VoxFormer's query proposals; the others get a learned mask token).
    proposal_radius : int
        With ``queries="depth"``: how far (in voxels, a cube) a depth proposal reaches.
    position_channels : bool
        Feed the 3D head the two position channels (forward distance and height).
    head_levels : int
        Stride-2 levels of the 3D head (2, 1 or 0): the smaller, the less of the scene the
        head can complete beyond what the depth and the image show around each voxel.
    depth_error_scale : float
        Scales the frozen depth model's disparity noise and bias (1: the world's stereo-like
        model; the voxformer-like family's larger value stands for a monocular depth network,
        as VoxFormer's). The validation scenes of a demo run use the weights' value.
    variants : tuple of str
        Which of the four variants (``VARIANTS``) to train.
    family : str
        The network family these settings belong to (:data:`hcp.demo.config.FAMILIES`).

    Examples
    --------
    >>> TrainConfig().grid_shape
    (64, 64, 8)
    """

    data_seed: int = 0
    seeds: tuple[int, ...] = (0, 1, 2)
    voxel_size: float = 0.8
    downscale: float = 8.0
    n_train: int = 96
    std_head_epochs: int = 15
    std_head_batch: int = 8
    std_head_lr: float = 3e-3
    steps: int = 2500
    batch: int = 4
    crop_size: int = 24
    lr: float = 1e-2
    weight_decay: float = 0.01
    class_weighting: str = "inverse-sqrt"
    empty_weight: float = 1.0
    image_channels: int = 12
    depth_channels: int = 6
    hidden_channels: int = 16
    depth_base_channels: int = 4
    depth_error_scale: float = 1.0
    queries: str = "dense"
    proposal_radius: int = 1
    position_channels: bool = True
    head_levels: int = 2
    variants: tuple[str, ...] = VARIANT_NAMES
    family: str = "default"

    def __post_init__(self) -> None:
        _positive_ints(self, ("n_train", "std_head_epochs", "std_head_batch", "steps", "batch",
                              "image_channels", "depth_channels", "hidden_channels",
                              "depth_base_channels"))
        _positive_floats(self, ("voxel_size", "downscale", "lr", "std_head_lr",
                                "depth_error_scale", "empty_weight"))
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds: expected distinct training seeds, got {self.seeds!r}")
        for position, seed in enumerate(self.seeds):
            if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
                raise ValueError(f"seeds: entry {position} is {seed!r}, expected an int >= 0")
        if self.crop_size < 4 or self.crop_size % 4 or self.crop_size > min(self.grid_shape[:2]):
            raise ValueError(f"crop_size: expected a multiple of 4 that fits the grid "
                             f"{self.grid_shape[:2]}, got {self.crop_size}")
        if self.class_weighting not in CLASS_WEIGHTINGS:
            raise ValueError(f"class_weighting: expected one of {list(CLASS_WEIGHTINGS)}, got "
                             f"{self.class_weighting!r}")
        if self.queries not in QUERY_MODES:
            raise ValueError(f"queries: expected one of {list(QUERY_MODES)}, got "
                             f"{self.queries!r}")
        if isinstance(self.proposal_radius, bool) or not isinstance(self.proposal_radius, int) \
                or self.proposal_radius < 0:
            raise ValueError(f"proposal_radius: expected an int >= 0, got "
                             f"{self.proposal_radius!r}")
        if isinstance(self.head_levels, bool) or self.head_levels not in (0, 1, 2):
            raise ValueError(f"head_levels: expected 0, 1 or 2, got {self.head_levels!r}")
        if not isinstance(self.position_channels, bool):
            raise ValueError(f"position_channels: expected True or False, got "
                             f"{self.position_channels!r}")
        if not self.variants or len(set(self.variants)) != len(self.variants):
            raise ValueError(f"variants: expected distinct variant names, got {self.variants!r}")
        for position, name in enumerate(self.variants):
            if name not in VARIANT_NAMES:
                raise ValueError(f"variants: entry {position} is {name!r}, expected one of "
                                 f"{list(VARIANT_NAMES)}")
        if self.family not in FAMILIES:
            raise ValueError(f"family: expected one of {list(FAMILIES)}, got {self.family!r}")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise ValueError(f"weight_decay: expected a number >= 0, got {self.weight_decay!r}")

    @property
    def grid_shape(self) -> tuple[int, int, int]:
        """The SemanticKITTI volume (51.2 x 51.2 x 6.4 m) at ``voxel_size``."""
        return tuple(int(round(extent / self.voxel_size)) for extent in (51.2, 51.2, 6.4))

    def replace(self, **changes) -> TrainConfig:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict:
        """The settings as a plain JSON-ready dict (tuples as lists)."""
        return {k: list(v) if isinstance(v, tuple) else v
                for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, values: dict) -> TrainConfig:
        """The inverse of :meth:`as_dict` (unknown keys are an error)."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ValueError(f"train config: unknown settings {unknown}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})


def family_config(family: str, **changes) -> TrainConfig:
    """The training settings of one network family, with further ``changes`` on top.

    Examples
    --------
    >>> config = family_config("voxformer-like")
    >>> config.variants, config.family, config.queries, config.head_levels
    (('base', 'depth-up'), 'voxformer-like', 'depth', 0)
    >>> family_config("default", steps=10).steps
    10
    """
    if family not in FAMILIES:
        raise ValueError(f"family: expected one of {list(FAMILIES)}, got {family!r}")
    return TrainConfig(**{**FAMILIES[family], "family": family, **changes})


@dataclass(frozen=True)
class DemoConfig:
    """Everything that decides the demo's numbers once the networks are given.

    Attributes
    ----------
    n_val : int
        Validation scenes (drawn from the weights' ``data_seed``, distinct from the training
        scenes); split by scene into calibration and test for the conformal tables.
    n_table1 : int
        The first ``n_table1`` validation scenes score Table 1's ablation (every variant of
        every training seed); at most ``n_val``.
    calibration_fraction : float
        Share of the validation scenes used for calibration (the paper: 30 %).
    split_seeds : tuple of int
        Seeds of the random calibration / test splits (by scene, and the voxel split beside
        it); every conformal number is the mean ± std over them. The first one's split is
        the one the detailed sections (by range, trade-off, sweeps, scene) show.
    families : tuple of str
        Network families evaluated (``FAMILIES``; the first is the one the detailed
        sections show and the top-level ``table1``/``table2`` keys of the summary hold).
    floor_draws : int
        Monte Carlo draws of the iid floor of CovGap.
    cache : bool
        Read and write the scene cache (:mod:`hcp.demo.scenes`).
    cache_dir : str or None
        The cache's root (default ``$HCP_CACHE/demo`` or ``~/.cache/hcp/demo``).
    scale : float
        λ of the per-class targets in Table 2 (``α_y = λ × argmax error``).
    scales : tuple of float
        λ values of the Figure 5 sweep.
    recall_targets : tuple of float
        Occupied-recall targets of the Figure 4 sweep (``occupied_alpha = 1 - target``).
    occupied_alpha_rule : float or str
        The rare classes' occupied α of HCP: a number in (0, 1) (default 0.1, the estimator's
        default), or ``"even"`` for the split ``1 - α_o = sqrt(1 - α_y)``. The report shows
        both; this one is the headline.
    epsilon : float
        ε of the KL geometric score.
    ranges : tuple of float
        Evaluation ranges in metres (VoxFormer's 12.8 / 25.6 / 51.2 m).
    threads : int
        torch CPU threads, and worker processes for generating the validation scenes.
    all_seeds : bool
        Evaluate the networks of every shipped training seed (Table 1 mean ± std). Without it
        only the first seed's networks are evaluated and Table 1's spread is left out.
    quick : bool
        The small preset (fewer validation scenes, shorter sweeps) of the tests.

    Examples
    --------
    >>> quick_config().n_val, default_config().n_val
    (30, 200)
    """

    n_val: int = 200
    n_table1: int = 48
    calibration_fraction: float = 0.3
    split_seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    families: tuple[str, ...] = tuple(FAMILIES)
    floor_draws: int = 4000
    scale: float = 0.86
    scales: tuple[float, ...] = (0.86, 0.89, 0.92, 0.95, 0.98)
    recall_targets: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 0.9, 0.95)
    occupied_alpha_rule: float | str = 0.1
    epsilon: float = 1e-3
    ranges: tuple[float, ...] = RANGES
    threads: int = 2
    all_seeds: bool = True
    quick: bool = False
    cache: bool = True
    cache_dir: str | None = None

    def __post_init__(self) -> None:
        _positive_ints(self, ("threads", "n_table1", "floor_draws"))
        if isinstance(self.n_val, bool) or not isinstance(self.n_val, int) or self.n_val < 2:
            raise ValueError(f"n_val: expected at least 2 validation scenes, got {self.n_val!r}")
        if self.n_table1 > self.n_val:
            raise ValueError(f"n_table1: expected at most n_val = {self.n_val} scenes, got "
                             f"{self.n_table1}")
        if not self.split_seeds or len(set(self.split_seeds)) != len(self.split_seeds):
            raise ValueError(f"split_seeds: expected distinct seeds, got {self.split_seeds!r}")
        for position, seed in enumerate(self.split_seeds):
            if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
                raise ValueError(f"split_seeds: entry {position} is {seed!r}, expected an "
                                 "int >= 0")
        if not self.families or len(set(self.families)) != len(self.families):
            raise ValueError(f"families: expected distinct family names, got {self.families!r}")
        for position, name in enumerate(self.families):
            if name not in FAMILIES:
                raise ValueError(f"families: entry {position} is {name!r}, expected one of "
                                 f"{list(FAMILIES)}")
        n_cal = int(round(self.calibration_fraction * self.n_val))
        if not 0 < n_cal < self.n_val:
            raise ValueError(
                f"calibration_fraction: {self.calibration_fraction} of {self.n_val} validation "
                "scenes leaves no calibration or no test scene")
        _positive_floats(self, ("scale", "epsilon"))
        if self.scale >= 1:
            raise ValueError(f"scale: expected λ in (0, 1), got {self.scale!r}")
        for name, values in (("scales", self.scales), ("recall_targets", self.recall_targets)):
            if not values:
                raise ValueError(f"{name}: expected at least one value")
            for position, value in enumerate(values):
                if not 0 < value < 1:
                    raise ValueError(f"{name}: value {value} at index {position} is outside (0, 1)")
        for position, value in enumerate(self.ranges):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"ranges: value {value!r} at index {position} is not positive")
        rule = self.occupied_alpha_rule
        if rule != "even" and not (isinstance(rule, float | int) and 0 < rule < 1):
            raise ValueError(
                f"occupied_alpha_rule: expected 'even' or a number in (0, 1), got {rule!r}")

    def replace(self, **changes) -> DemoConfig:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict:
        """The settings as a plain JSON-ready dict (tuples as lists)."""
        return {k: list(v) if isinstance(v, tuple) else v
                for k, v in dataclasses.asdict(self).items()}


def default_config() -> DemoConfig:
    """The full demo: 200 validation scenes (Table 1 on the first 48), five split seeds, both
    families, every shipped training seed evaluated."""
    return DemoConfig()


def quick_config() -> DemoConfig:
    """The ``--quick`` demo: 30 validation scenes (Table 1 on the first 8), two split seeds,
    the first training seed only, short sweeps."""
    return DemoConfig(n_val=30, n_table1=8, split_seeds=(0, 1), scales=(0.86, 0.98),
                      recall_targets=(0.5, 0.9), floor_draws=2000, all_seeds=False, quick=True)
