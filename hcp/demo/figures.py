"""The demo's PNG figures (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from hcp.occ.synthetic import CLASS_COLORS  # noqa: E402
from hcp.tradeoff import plot_geometric_tradeoff  # noqa: E402

__all__ = ["bird_eye", "plot_tradeoff", "plot_scale_sweep", "plot_scene", "plot_training"]

_UNSEEN_GREY = 0.5


def bird_eye(labels: np.ndarray) -> np.ndarray:
    """RGB bird's-eye view of an (X, Y, Z) label volume: the highest occupied class per column.

    Columns with no seen voxel (all 255) are grey; forward is up and left is left.

    Examples
    --------
    >>> labels = np.zeros((2, 3, 4), dtype=np.uint8)
    >>> labels[0, 0, 1] = 9
    >>> labels[1] = 255
    >>> bird_eye(labels).shape
    (2, 3, 3)
    """
    occupied = (labels > 0) & (labels < 255)
    height = labels.shape[2]
    # index of the highest occupied voxel per column (argmax over the reversed z axis)
    top = height - 1 - np.argmax(occupied[:, :, ::-1], axis=2)
    classes = np.take_along_axis(labels, top[:, :, None], axis=2)[:, :, 0]
    classes = np.where(occupied.any(axis=2), classes, 0)
    image = CLASS_COLORS[classes.astype(np.int64)].copy()
    image[(labels == 255).all(axis=2)] = _UNSEEN_GREY
    return image[::-1, ::-1]


def plot_tradeoff(table: pd.DataFrame, no_cp: dict, path: Path, model: str = "base") -> None:
    """Figure 4: geometry IoU vs occupied recall, one panel per rare class."""
    part = table[table["model"] == model]
    classes = list(dict.fromkeys(part["rare_class"]))
    fig, axes = plt.subplots(1, max(len(classes), 1), figsize=(5.2 * max(len(classes), 1), 3.8),
                             squeeze=False)
    for ax, name in zip(axes[0], classes, strict=False):
        plot_geometric_tradeoff(part[part["rare_class"] == name], no_cp_iou=no_cp["iou"], ax=ax,
                                title=f"{name} ({model} model)")
        argmax_recall = no_cp.get(name)
        if argmax_recall is not None and np.isfinite(argmax_recall):
            ax.plot([100 * argmax_recall], [100 * no_cp["iou"]], "k*", markersize=10,
                    label="argmax")
            ax.legend(frameon=False, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_scale_sweep(table: pd.DataFrame, path: Path) -> None:
    """Figure 5: CovGap and AvgSize against λ for SCP, CCCP and HCP."""
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
    for method, part in table.groupby("method", sort=False):
        axes[0].plot(part["scale"], part["CovGap"], marker="o", label=method)
        axes[1].plot(part["scale"], part["AvgSize"], marker="o", label=method)
        axes[2].plot(part["AvgSize"], part["CovGap"], marker="o", label=method)
    names = [("λ", "CovGap"), ("λ", "AvgSize"), ("AvgSize", "CovGap")]
    for ax, (x, y) in zip(axes, names, strict=True):
        ax.set_xlabel(x)
        ax.set_ylabel(y)
        ax.grid(alpha=0.3)
        ax.legend(frameon=False)
    axes[0].set_title("coverage gap (lower is better)")
    axes[1].set_title("average set size (lower is better)")
    axes[2].set_title("each point one λ")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_scene(image: np.ndarray, sigma_hat: np.ndarray, sigma_true: np.ndarray,
               truth: np.ndarray, base: np.ndarray, depth_up: np.ndarray,
               rare_flags: np.ndarray, rare_truth: np.ndarray, path: Path,
               title: str = "") -> None:
    """One test scene: camera image, σ̂ and true σ, and bird's-eye views of the volumes.

    ``truth`` has 255 where unseen; ``base`` / ``depth_up`` are argmax volumes; ``rare_flags``
    marks (X, Y) columns where HCP's set contains a rare class, ``rare_truth`` the columns
    holding a rare-class voxel.
    """
    fig = plt.figure(figsize=(15, 8.5))
    grid = fig.add_gridspec(3, 4, height_ratios=[1, 1, 3.2])
    top = [fig.add_subplot(grid[0, :2]), fig.add_subplot(grid[0, 2:]),
           fig.add_subplot(grid[1, :2]), fig.add_subplot(grid[1, 2:])]
    top[0].imshow(image.transpose(1, 2, 0))
    top[0].set_title("camera image")
    vmax = float(np.quantile(sigma_true, 0.95))
    shown = top[1].imshow(sigma_hat, cmap="viridis", vmin=0, vmax=vmax)
    top[1].set_title("σ̂ of the trained head (m)")
    fig.colorbar(shown, ax=top[1], fraction=0.02)
    shown = top[2].imshow(sigma_true, cmap="viridis", vmin=0, vmax=vmax)
    top[2].set_title("true σ of the depth error model (m)")
    fig.colorbar(shown, ax=top[2], fraction=0.02)
    top[3].axis("off")
    top[3].text(0.0, 0.5, "Bird's-eye views below: forward is up, the camera sits at the\n"
                "bottom centre; grey = never seen. HCP panel: red = columns where HCP's\n"
                "set holds person or bicyclist, white ring = a true rare-class voxel.",
                va="center", fontsize=9)
    bottom = [fig.add_subplot(grid[2, i]) for i in range(4)]
    seen = truth != 255
    panels = [(bird_eye(truth), "ground truth (seen voxels)"),
              (bird_eye(np.where(seen, base, 255)), "base prediction (seen voxels)"),
              (bird_eye(np.where(seen, depth_up, 255)), "Depth-UP prediction (seen voxels)")]
    for ax, (picture, name) in zip(bottom, panels, strict=False):
        ax.imshow(picture)
        ax.set_title(name)
    flags = bird_eye(np.where(seen, base, 255)) * 0.35
    flags[rare_flags[::-1, ::-1]] = (1.0, 0.1, 0.1)
    bottom[3].imshow(flags)
    ring_rows, ring_cols = np.nonzero(rare_truth[::-1, ::-1])
    bottom[3].scatter(ring_cols, ring_rows, s=40, facecolors="none", edgecolors="white",
                      linewidths=0.8)
    bottom[3].set_title("HCP: rare-class flags (base model)")
    for ax in top[:3] + bottom:
        ax.set_xticks([])
        ax.set_yticks([])
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_training(std_head_loss: list[float], losses: dict[str, list[float]], path: Path
                  ) -> None:
    """Loss curves: the σ̂ head (KL loss) and every occupancy network (cross-entropy)."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
    axes[0].plot(std_head_loss)
    axes[0].set_title("σ̂ head: Gaussian KL loss per step")
    window = 20
    for name, history in losses.items():
        history = np.asarray(history)
        if history.size >= window:
            smooth = np.convolve(history, np.ones(window) / window, mode="valid")
        else:
            smooth = history
        axes[1].plot(smooth, label=name)
    axes[1].set_title(f"occupancy networks: cross-entropy ({window}-step mean)")
    axes[1].legend(frameon=False)
    for ax in axes:
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
