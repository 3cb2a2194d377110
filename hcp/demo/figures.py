"""The demo's PNG figures (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from hcp.occ.synthetic import CLASS_COLORS, CLASS_NAMES  # noqa: E402
from hcp.tradeoff import plot_geometric_tradeoff  # noqa: E402

__all__ = ["bird_eye", "plot_tradeoff", "plot_occupied_alpha", "relative_limits",
           "plot_scale_sweep", "plot_scene", "plot_training"]

_UNSEEN_GREY = 0.5  # never observed along the drive (label 255): not scored
_HIDDEN_GREY = 0.82  # labelled, but hidden from the input frame's camera: scored
# HCP's rare-class flags: no class colour is this yellow, and red stays the person colour.
_FLAG_COLOR = (1.0, 0.92, 0.0)


def bird_eye(labels: np.ndarray, hidden: np.ndarray | None = None) -> np.ndarray:
    """RGB bird's-eye view of an (X, Y, Z) label volume: the highest occupied class per column.

    Columns with no labelled voxel (all 255) are mid grey ("never observed"). With ``hidden``,
    an (X, Y) bool mask, those columns are light grey instead ("labelled, but hidden from the
    input camera"). Forward is up and left is left.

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
    if hidden is not None:
        image[hidden] = _HIDDEN_GREY
    return image[::-1, ::-1]


#: The paper's Figure 4 claim (α-OCC, Section 4.3), printed on our figure beside our numbers.
PAPER_CLAIM = "+45 % person occupied recall for −3.4 % IoU (VoxFormer, SemanticKITTI)"


def claim_text(claim: dict, family: str) -> str:
    """Our counterpart of :data:`PAPER_CLAIM` from ``summary["figure4"][family]``.

    Examples
    --------
    >>> print(claim_text({"person_recall_gain_pct": 12.0, "person_recall_gain_pct_std": 1.0,
    ...                   "iou_change_pct": -2.0, "iou_change_pct_std": 0.5}, "default"))
    ours: +12.0 ± 1.0 % person occupied recall for -2.0 ± 0.5 % IoU (default family, KL gate at α_o)
    """
    def value(key: str) -> str:
        mean, std = claim.get(key, float("nan")), claim.get(f"{key}_std", float("nan"))
        spread = f" ± {std:.1f}" if std is not None and np.isfinite(std) else ""
        return f"{mean:+.1f}{spread}" if mean is not None and np.isfinite(mean) else "n/a"

    return (f"ours: {value('person_recall_gain_pct')} % person occupied recall for "
            f"{value('iou_change_pct')} % IoU ({family} family, KL gate at α_o)")


def plot_tradeoff(table: pd.DataFrame, no_cp: dict, targets, path: Path,
                  claim: dict | None = None, family: str = "default") -> None:
    """Figure 4: geometry IoU vs occupied recall, one panel per (model, rare class).

    Dotted vertical lines are the target recalls; the star is the argmax without CP; the
    ringed point is the KL curve's highest IoU. The paper's claim and ours (``claim``, from
    ``summary["figure4"][family]``) are printed under the panels.
    """
    models = list(dict.fromkeys(table["model"])) if len(table) else []
    classes = list(dict.fromkeys(table["rare_class"])) if len(table) else []
    n_rows, n_cols = max(len(models), 1), max(len(classes), 1)
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(5.4 * n_cols, 3.9 * n_rows),
                             squeeze=False)
    for row, model in enumerate(models):
        for col, name in enumerate(classes):
            ax = axes[row][col]
            part = table[(table["model"] == model) & (table["rare_class"] == name)]
            if not len(part):
                ax.set_visible(False)
                continue
            plot_geometric_tradeoff(part, no_cp_iou=no_cp[model]["iou"], ax=ax,
                                    title=f"{name} ({model} model)")
            for target in targets:
                ax.axvline(100 * target, color="0.75", linestyle=":", linewidth=0.9, zorder=0)
            kl = part[part["score"] == "kl"]
            best = kl.loc[kl["iou"].idxmax()]
            ax.plot([100 * best["achieved_recall"]], [100 * best["iou"]], "o", markersize=13,
                    markerfacecolor="none", markeredgecolor="C0", label="best KL point")
            recall = no_cp[model].get(name)
            if recall is not None and np.isfinite(recall):
                ax.plot([100 * recall], [100 * no_cp[model]["iou"]], "k*", markersize=11,
                        label=f"argmax (no CP): recall {100 * recall:.0f} %")
            ax.legend(frameon=False, fontsize=7.5, loc="best")
    fig.suptitle("Figure 4 analogue: geometry IoU against the rare class's occupied recall "
                 f"(dotted: target recalls; {family} family)", fontsize=10)
    note = f"paper: {PAPER_CLAIM}"
    if claim is not None:
        note += "\n" + claim_text(claim, family)
    fig.text(0.5, 0.01, note, ha="center", va="bottom", fontsize=8.5,
             bbox={"boxstyle": "round", "facecolor": "0.95", "edgecolor": "0.6"})
    fig.tight_layout(rect=(0, 0.09 if n_rows == 1 else 0.05, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def relative_limits(values, reference: float, least: float = 0.05) -> tuple[float, float]:
    """Axis limits holding ``values`` and at least ``reference`` ± ``least`` (relative).

    A curve that moves by 1 % then looks like 1 %, not like the whole height of the panel.

    Examples
    --------
    >>> [round(v, 4) for v in relative_limits([0.410, 0.4155], 0.415)]
    [0.3922, 0.4378]
    >>> [round(v, 3) for v in relative_limits([0.2, 0.5], 0.4)]
    [0.185, 0.515]
    """
    values = np.asarray(values, dtype=np.float64)
    low = min(float(values.min()), reference * (1 - least))
    high = max(float(values.max()), reference * (1 + least))
    pad = 0.05 * (high - low)
    return low - pad, high + pad


def plot_occupied_alpha(sweep: pd.DataFrame, base_results, rule, path: Path) -> None:
    """HCP's α_o trade-off: set size, coverage gap and achieved recall against target recall.

    Colours are fixed per curve: HCP blue, CCCP orange (dashed), the gate's flagged share green
    (on its own right-hand axis), HCP's non-vacuous CovGap purple.
    """
    hcp_color, cccp_color, share_color, non_vacuous_color = "C0", "C1", "C2", "C4"
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    x = 100 * sweep["target_recall"]
    by_name = {r.name: r for r in base_results}
    cccp = by_name.get("CCCP")
    axes[0].plot(x, sweep["AvgSize"], marker="o", color=hcp_color, label="HCP AvgSize")
    if cccp is not None:
        axes[0].axhline(cccp.avgsize, color=cccp_color, linestyle="--", label="CCCP AvgSize")
    reference = cccp.avgsize if cccp is not None else float(np.median(sweep["AvgSize"]))
    axes[0].set_ylim(*relative_limits(sweep["AvgSize"], reference))
    axes[0].set_title("set size (lower is better; axis at least ±5 % of CCCP's)")
    axes[0].set_ylabel("AvgSize (classes per voxel)")
    share_axis = axes[0].twinx()
    share_axis.plot(x, 100 * sweep["flagged"], marker="s", color=share_color, linestyle="-.",
                    label="voxels the gate flags (right axis)")
    share_axis.set_ylabel("voxels the gate flags (%)", color=share_color)
    share_axis.tick_params(axis="y", colors=share_color)
    axes[1].plot(x, sweep["CovGap"], marker="o", color=hcp_color, label="HCP, all classes")
    axes[1].plot(x, sweep["CovGap_non_vacuous"], marker="^", color=non_vacuous_color,
                 label="HCP, non-vacuous classes")
    if cccp is not None:
        axes[1].axhline(cccp.covgap, color=cccp_color, linestyle="--", label="CCCP, all classes")
    axes[1].set_title("coverage gap (lower is better)")
    axes[1].set_ylabel("CovGap")
    for column in [c for c in sweep.columns if c.startswith("recall_")]:
        axes[2].plot(x, 100 * sweep[column], marker="o", label=column[len("recall_"):])
    axes[2].plot([x.min(), x.max()], [x.min(), x.max()], color="0.5", linestyle=":",
                 label="achieved = target")
    axes[2].set_title("achieved occupied recall of each rare class")
    axes[2].set_ylabel("occupied recall on test (%)")
    for ax in axes:
        for target in x:
            ax.axvline(target, color="0.8", linestyle=":", linewidth=0.8, zorder=0)
        if rule != "even":
            ax.axvline(100 * (1 - float(rule)), color="k", linewidth=0.8, alpha=0.6,
                       label="Table 2's α_o")
        ax.set_xlabel("target occupied recall 1 − α_o of the rare classes (%)")
        ax.grid(alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    more_handles, more_labels = share_axis.get_legend_handles_labels()
    axes[0].legend(handles + more_handles, labels + more_labels, frameon=False, fontsize=8)
    for ax in axes[1:]:
        ax.legend(frameon=False, fontsize=8)
    fig.suptitle("HCP's α_o trade-off on the base model (dotted: each target recall)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_scale_sweep(table: pd.DataFrame, path: Path, model: str = "base") -> None:
    """Figure 5: CovGap and AvgSize against λ for SCP, CCCP and HCP on one model."""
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
    axes[2].set_title("each point one λ (bottom left is best)")
    fig.suptitle(f"Figure 5 analogue: the per-class targets α_y = λ · (error of the argmax) "
                 f"swept over λ, on the {model} model", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _legend_classes(volumes) -> list[int]:
    present = set()
    for volume in volumes:
        values = np.unique(volume)
        present.update(int(v) for v in values if 0 < v < 255)
    return sorted(present)


def plot_scene(image: np.ndarray, depth: np.ndarray, sigma_hat: np.ndarray,
               sigma_true: np.ndarray, truth: np.ndarray, visible: np.ndarray,
               base: np.ndarray, depth_up: np.ndarray,
               rare_flags: np.ndarray, rare_truth: np.ndarray, path: Path,
               title: str = "") -> None:
    """One test scene: camera image, σ̂ and true σ, bird's-eye views of the volumes, legend.

    ``depth`` is the true depth (inf where the pixel's ray hits nothing; blank in the σ maps).

    ``truth`` has 255 where never observed; ``visible`` marks the voxels the input camera
    sees; ``base`` / ``depth_up`` are argmax volumes; ``rare_flags`` marks (X, Y) columns
    where HCP's set contains a rare class, ``rare_truth`` the columns holding a rare voxel.
    """
    fig = plt.figure(figsize=(16, 5.7), layout="constrained")
    outer = fig.add_gridspec(2, 1, height_ratios=[1, 2.1])
    top = outer[0].subgridspec(1, 3)
    bottom = outer[1].subgridspec(1, 6, width_ratios=[1, 1, 1, 1, 1, 0.55])
    ax = fig.add_subplot(top[0])
    ax.imshow(image.transpose(1, 2, 0))
    ax.set_title("camera image (the networks' only input)", fontsize=9)
    # pixels without a hit (sky) have no depth error: blank
    hit = np.isfinite(depth)
    vmax = float(np.quantile(sigma_true[hit], 0.95)) if hit.any() else 1.0
    for position, (picture, name) in enumerate(((sigma_hat, "σ̂ of the trained head (m)"),
                                                (sigma_true, "true σ of the depth error (m)"))):
        ax = fig.add_subplot(top[position + 1])
        shown = ax.imshow(np.where(hit, picture, np.nan), cmap="viridis", vmin=0, vmax=vmax)
        ax.set_title(name, fontsize=9)
        fig.colorbar(shown, ax=ax, fraction=0.03, pad=0.01)
    labelled = truth != 255
    seen = np.where(visible & labelled, truth, 255)
    # columns with labelled voxels of which the input camera sees none
    hidden = labelled.any(axis=2) & ~(visible & labelled).any(axis=2)
    panels = [(truth, None, "ground truth (labelled along the drive)"),
              (seen, hidden, "the part the input camera sees"),
              (np.where(labelled, base, 255), None, "base argmax"),
              (np.where(labelled, depth_up, 255), None, "Depth-UP argmax")]
    axes = []
    for position, (volume, hidden_columns, name) in enumerate(panels):
        ax = fig.add_subplot(bottom[position])
        ax.imshow(bird_eye(volume, hidden_columns))
        ax.set_title(name, fontsize=9)
        axes.append(ax)
    ax = fig.add_subplot(bottom[4])
    flags = bird_eye(np.where(labelled, base, 255)) * 0.35
    flags[rare_flags[::-1, ::-1]] = _FLAG_COLOR
    ax.imshow(flags)
    ring_rows, ring_cols = np.nonzero(rare_truth[::-1, ::-1])
    ax.scatter(ring_cols, ring_rows, s=30, facecolors="none", edgecolors="deepskyblue",
               linewidths=0.9)
    ax.set_title("HCP (base): yellow = set holds person\nor bicyclist; blue rings = true ones",
                 fontsize=9)
    axes.append(ax)
    for ax in fig.axes:
        if ax.images:
            ax.set_xticks([])
            ax.set_yticks([])
    legend = fig.add_subplot(bottom[5])
    legend.axis("off")
    from matplotlib.patches import Patch

    classes = _legend_classes([truth, np.where(labelled, base, 255),
                               np.where(labelled, depth_up, 255)])
    handles = [Patch(color=CLASS_COLORS[c], label=CLASS_NAMES[c]) for c in classes]
    handles.append(Patch(color=(_UNSEEN_GREY,) * 3, label="never observed (not scored)"))
    handles.append(Patch(color=(_HIDDEN_GREY,) * 3, label="hidden from the camera\n(scored)"))
    handles.append(Patch(color=CLASS_COLORS[0], label="empty column"))
    legend.legend(handles=handles, loc="center left", frameon=False, fontsize=8,
                  title="classes", title_fontsize=9)
    axes[0].set_ylabel("forward ↑ (camera at the bottom)", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_training(losses: dict, path: Path) -> None:
    """Loss curves of the shipped networks: the σ̂ head (KL loss) and every occupancy network
    (cross-entropy), a running mean over a twentieth of the steps; one line per seed."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.0))
    head = np.asarray(losses.get("sigma_head", []), dtype=np.float64)
    axes[0].plot(head)
    axes[0].set_title("σ̂ head: Gaussian KL loss per step", fontsize=10)
    axes[0].set_ylabel("loss (mean over pixels)")
    colors = {"base": "C0", "pgc": "C1", "pss": "C2", "depth-up": "C3"}
    labelled = set()
    for key, history in losses.items():
        if "/" not in key:
            continue
        seed, variant = key.split("/", 1)
        history = np.asarray(history, dtype=np.float64)
        window = max(1, history.size // 20)
        smooth = np.convolve(history, np.ones(window) / window, mode="valid")
        label = variant if variant not in labelled else None
        labelled.add(variant)
        axes[1].plot(np.arange(smooth.size) + window, smooth, color=colors.get(variant),
                     alpha=0.8, linewidth=1, label=label)
    axes[1].set_title("occupancy networks: cross-entropy\n(running mean; one line per seed)",
                      fontsize=10)
    axes[1].set_ylabel("class-weighted cross-entropy")
    axes[1].legend(frameon=False)
    for ax in axes:
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
