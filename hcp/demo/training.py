"""``hcp demo train``: train the σ̂ head and the four occupancy networks, save the weights.

The demo ships the result of :func:`train_weights` with :data:`hcp.demo.config.TrainConfig`'s
defaults in ``hcp/demo/weights/``; running it again (any seeds, any number of processes)
retrains from scratch, and ``hcp demo --weights DIR`` evaluates the new weights.

What is written into ``out_dir``:

* ``sigma_head.pt`` — the σ̂ head's ``state_dict`` (direct modeling, trained once);
* ``seed{S}-{variant}.pt`` — one occupancy network per training seed and variant
  (``base``, ``pgc``, ``pss``, ``depth-up``), each a plain ``state_dict``
  (``torch.load(path, weights_only=True)`` reads it);
* ``weights.json`` — the ``TrainConfig``, the git commit of the code that trained them
  (and whether its tree had uncommitted changes), the command, torch's version, the wall
  time and each file's SHA-256;
* ``losses.json`` — the loss of every training step of every network;
* ``train.log`` — one line per progress report (also printed when not on a terminal).

Every network trains in its own process on one torch thread, so the weights do not depend on
``jobs``: ``jobs`` only decides how many train at once.

Training can be split over several runs: a network whose ``.pt`` file is already in
``out_dir`` (with a ``weights.json`` of the same settings) is kept, not retrained, and every
network's file, ``losses.json`` and ``weights.json`` (``"complete": false`` until every
network is there) are written as soon as it is done. :func:`train_families` trains several
network families (:data:`hcp.demo.config.FAMILIES`) in one call: the ``"default"`` family
into ``out_dir`` itself, every other one into ``out_dir/<family>``.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from hcp.demo import data as demo_data
from hcp.demo.config import VARIANTS, TrainConfig
from hcp.demo.network import OccupancyNetwork, class_weights, train_occupancy
from hcp.occ.synthetic import CLASS_NAMES

__all__ = ["train_weights", "train_families", "family_dir", "ShippedWeights", "load_weights",
           "default_weights_dir", "network_file", "build_network", "git_commit",
           "world_fingerprint"]

N_CLASSES = len(CLASS_NAMES)

# Relative cost of one step of each variant (PSS adds the depth encoder), to start the slow
# networks first so that the processes finish together.
_COST = {"base": 1.0, "pgc": 1.0, "pss": 1.3, "depth-up": 1.3}


def default_weights_dir() -> Path:
    """The folder of the weights shipped inside the package (``hcp/demo/weights``)."""
    return Path(__file__).resolve().parent / "weights"


def network_file(seed: int, variant: str) -> str:
    """File name of one trained occupancy network.

    Examples
    --------
    >>> network_file(1, "depth-up")
    'seed1-depth-up.pt'
    """
    return f"seed{seed}-{variant}.pt"


def git_commit(where: Path | None = None) -> dict:
    """``{"commit": sha or "unknown", "dirty": bool or None}`` of the checkout holding ``hcp``."""
    where = Path(__file__).resolve().parents[2] if where is None else where
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=where, capture_output=True,
                             text=True, check=True, timeout=20).stdout.strip()
        status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                                cwd=where, capture_output=True, text=True, check=True,
                                timeout=20).stdout
    except (OSError, subprocess.SubprocessError):
        return {"commit": "unknown", "dirty": None}
    return {"commit": sha, "dirty": bool(status.strip())}


def world_fingerprint() -> str:
    """SHA-256 of the synthetic world's source (``hcp/occ/synthetic``), to tell whether the world
    the weights were trained on is the one a demo run generates."""
    import hcp.occ.synthetic as synthetic

    folder = Path(synthetic.__file__).resolve().parent
    digest = hashlib.sha256()
    for path in sorted(folder.glob("*.py")):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def build_network(config: TrainConfig, variant: str,
                  projection: demo_data.VoxelProjection | None = None) -> OccupancyNetwork:
    """An untrained occupancy network of ``variant`` with the widths of ``config``."""
    flags = {name: (pgc, pss) for name, pgc, pss in VARIANTS}
    if variant not in flags:
        raise ValueError(f"variant: expected one of {sorted(flags)}, got {variant!r}")
    pgc, pss = flags[variant]
    projection = demo_data.voxel_projection(config) if projection is None else projection
    return OccupancyNetwork(projection, N_CLASSES, config.image_channels, config.depth_channels,
                            config.hidden_channels, pgc=pgc, pss=pss,
                            depth_base_channels=config.depth_base_channels,
                            queries=config.queries, proposal_radius=config.proposal_radius,
                            position_channels=config.position_channels,
                            head_levels=config.head_levels)


def family_dir(out_dir, family: str) -> Path:
    """Where ``train_families`` writes one family: ``out_dir`` for ``"default"``, else
    ``out_dir/<family>``.

    Examples
    --------
    >>> family_dir("w", "default").as_posix(), family_dir("w", "voxformer-like").as_posix()
    ('w', 'w/voxformer-like')
    """
    return Path(out_dir) if family == "default" else Path(out_dir) / family


def train_families(out_dir, families=None, *, jobs: int = 2, progress: bool = True,
                   command: str | None = None, **changes) -> dict:
    """Train every network family (default: all of :data:`~hcp.demo.config.FAMILIES`).

    ``changes`` (e.g. ``steps=10``) override every family's settings. Returns
    ``{family: weights.json content}``.
    """
    from hcp.demo.config import FAMILIES, family_config

    families = list(FAMILIES) if families is None else list(families)
    unknown = [f for f in families if f not in FAMILIES]
    if unknown:
        raise ValueError(f"families: unknown {unknown}, expected some of {list(FAMILIES)}")
    return {family: train_weights(family_dir(out_dir, family),
                                  family_config(family, **changes), jobs=jobs,
                                  progress=progress, command=command)
            for family in families}


# -- worker processes --------------------------------------------------------------------------
_WORKER: dict = {}


def _init_worker(arrays: dict, config: dict, queue) -> None:
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    _WORKER.update(arrays=arrays, config=TrainConfig.from_dict(config), queue=queue)


def _train_task(task: tuple[int, str]) -> tuple[int, str, dict, list[float], float]:
    seed, variant = task
    config: TrainConfig = _WORKER["config"]
    arrays = _WORKER["arrays"]
    queue = _WORKER["queue"]
    frames = demo_data.FrameSet(
        arrays["seeds"], torch.from_numpy(arrays["images"]), torch.from_numpy(arrays["depth"]),
        torch.from_numpy(arrays["depth_hat"]), torch.from_numpy(arrays["sigma_true"]),
        arrays["labels"], arrays["visible"])
    grids = torch.from_numpy(arrays["pgc" if variant in ("pgc", "depth-up") else "binary"])
    sigma = torch.from_numpy(arrays["sigma_hat"])
    torch.manual_seed(seed)
    net = build_network(config, variant)
    every = max(1, config.steps // 20)
    start = time.perf_counter()
    recent: list[float] = []

    def report(step: int, loss: float) -> None:
        recent.append(loss)
        if (step + 1) % every == 0 or step + 1 == config.steps:
            queue.put((seed, variant, step + 1, float(np.mean(recent)),
                       time.perf_counter() - start))
            recent.clear()

    history = train_occupancy(net, frames, grids, sigma, torch.from_numpy(arrays["weights"]),
                              steps=config.steps, batch=config.batch,
                              crop_size=config.crop_size, lr=config.lr,
                              weight_decay=config.weight_decay, seed=seed, report=report)
    state = {k: v.detach().clone() for k, v in net.state_dict().items()}
    return seed, variant, state, history, time.perf_counter() - start


class _Log:
    """Progress lines into ``train.log`` (and stdout off a terminal); a tqdm bar on one."""

    def __init__(self, path: Path, total_steps: int, progress: bool,
                 append: bool = False) -> None:
        self.file = path.open("a" if append else "w", encoding="utf-8")
        self.start = time.perf_counter()
        self.tty = progress and sys.stderr.isatty()
        self.echo = progress and not self.tty
        self.bar = None
        if self.tty:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total_steps, desc="training", unit="step")

    def line(self, text: str) -> None:
        stamp = time.strftime("%H:%M:%S")
        message = f"{stamp} [{time.perf_counter() - self.start:7.1f} s] {text}"
        self.file.write(message + "\n")
        self.file.flush()
        if self.echo:
            print(message, flush=True)
        elif self.bar is not None:
            self.bar.write(message)

    def advance(self, steps: int) -> None:
        if self.bar is not None:
            self.bar.update(steps)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        self.file.close()


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def train_weights(out_dir, config: TrainConfig | None = None, *, jobs: int = 2,
                  progress: bool = True, command: str | None = None) -> dict:
    """Train the σ̂ head and every (seed, variant) occupancy network; write them to ``out_dir``.

    Parameters
    ----------
    out_dir : path
        Created if missing. Networks already there (trained with the same settings) are
        kept; anything else is overwritten.
    config : TrainConfig, optional
        Defaults to ``TrainConfig()``, the settings of the shipped weights.
    jobs : int
        Networks trained at once, one process and one torch thread each.
    progress : bool
        A progress bar on a terminal; otherwise progress lines on stdout. ``train.log`` gets
        the lines either way.
    command : str, optional
        The command line to record in ``weights.json`` (default: ``sys.argv``).

    Returns
    -------
    dict
        The content of ``weights.json``.
    """
    config = TrainConfig() if config is None else config
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"jobs: expected a positive integer, got {jobs!r}")
    # The code that trains is the code of this moment: read the commit (and whether the tree
    # has uncommitted changes) before anything is written, train.log included, so weights
    # trained into a folder of the checkout itself (hcp/demo/weights) are not called "dirty".
    source = git_commit()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    previous = _previous_run(out, config)
    tasks = sorted(((seed, name) for seed in config.seeds for name in config.variants),
                   key=lambda task: -_COST[task[1]])
    log = _Log(out / "train.log", len(tasks) * config.steps, progress,
               append=previous is not None)
    threads = torch.get_num_threads()
    deterministic = torch.are_deterministic_algorithms_enabled()
    try:
        torch.set_num_threads(1)
        torch.use_deterministic_algorithms(True)
        return _train(out, config, tasks, jobs, log, command, source, previous)
    finally:
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(deterministic)
        log.close()


def _previous_run(out: Path, config: TrainConfig) -> dict | None:
    """The ``weights.json`` of an earlier run into ``out`` with the same settings, if any."""
    path = out / "weights.json"
    if not path.is_file():
        return None
    meta = json.loads(path.read_text())
    if meta.get("config") != config.as_dict():
        raise ValueError(f"out_dir: {out} holds weights trained with other settings "
                         f"({meta.get('config')}); use another folder or remove them")
    return meta


def _write_meta(out: Path, config: TrainConfig, tasks, command, source: dict, started: float,
                previous: dict | None, times: dict, losses: dict, jobs: int) -> dict:
    order = [name for name, _, _ in VARIANTS]
    networks = [network_file(s, v) for s, v in sorted(tasks, key=lambda t: (t[0],
                                                                            order.index(t[1])))]
    files = ["sigma_head.pt"] + [name for name in networks if (out / name).is_file()]
    (out / "losses.json").write_text(json.dumps(losses))
    earlier = previous.get("train_time_s", 0.0) if previous else 0.0
    meta = {
        "config": config.as_dict(),
        **source,
        "command": command if command is not None else " ".join(sys.argv),
        "torch": torch.__version__,
        "world": world_fingerprint(),
        "created": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "train_time_s": round(earlier + time.perf_counter() - started, 1),
        "network_train_time_s": times,
        "jobs": jobs,
        "complete": len(files) == len(networks) + 1,
        "files": {name: _sha256(out / name) for name in files},
    }
    (out / "weights.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return meta


def _train(out: Path, config: TrainConfig, tasks, jobs: int, log: _Log, command,
           source: dict, previous: dict | None) -> dict:
    import multiprocessing

    started = time.perf_counter()
    if previous is not None and previous.get("world") != world_fingerprint():
        raise ValueError(f"out_dir: {out} holds weights trained on another synthetic world")
    todo = [task for task in tasks if not (out / network_file(*task)).is_file()]
    log.line(f"training {len(todo)} of {len(tasks)} networks ({len(config.seeds)} seeds x "
             f"{len(config.variants)} variants; {len(tasks) - len(todo)} already in {out}), "
             f"{config.steps} steps each, {jobs} process(es); settings "
             f"{json.dumps(config.as_dict())}")
    train_seeds, _ = demo_data.frame_seeds(config.data_seed, config.n_train, 0)
    frames = demo_data.load_frames(train_seeds, config, workers=jobs)
    log.line(f"{len(frames)} training scenes generated")

    losses_path = out / "losses.json"
    losses = json.loads(losses_path.read_text()) if previous and losses_path.is_file() else {}
    times = dict(previous.get("network_train_time_s", {})) if previous else {}
    std_model = demo_data.GivenDepthModel.create()
    if previous is not None and (out / "sigma_head.pt").is_file():
        std_model.head.load_state_dict(torch.load(out / "sigma_head.pt", weights_only=True))
        log.line("σ̂ head read back from the earlier run")
    else:
        std_model, std_history = demo_data.train_std_head(frames, config)
        losses["sigma_head"] = [round(float(v), 6) for v in std_history]
        log.line(f"σ̂ head trained ({config.std_head_epochs} epochs, final KL loss "
                 f"{np.mean(std_history[-10:]):.3f})")
        torch.save(std_model.head.state_dict(), out / "sigma_head.pt")
    sigma = demo_data.predict_sigma(std_model, frames)
    meta = _write_meta(out, config, tasks, command, source, started, previous, times, losses,
                       jobs)
    if not todo:
        log.line(f"nothing to train; weights in {out}")
        return meta

    projection = demo_data.voxel_projection(config)
    binary, pgc = demo_data.voxel_grids(frames, sigma, projection, config.voxel_size)
    arrays = {
        "seeds": frames.seeds, "images": frames.images.numpy(), "depth": frames.depth.numpy(),
        "depth_hat": frames.depth_hat.numpy(), "sigma_true": frames.sigma_true.numpy(),
        "labels": frames.labels, "visible": frames.visible, "sigma_hat": sigma.numpy(),
        "binary": binary.numpy(), "pgc": pgc.numpy(),
        "weights": class_weights(frames.labels, N_CLASSES, config.class_weighting,
                                 config.empty_weight).numpy(),
    }
    context = multiprocessing.get_context("spawn")
    queue = context.Queue()
    done = threading.Event()
    last_step: dict = {}

    def listen() -> None:
        while not done.is_set() or not queue.empty():
            try:
                seed, variant, step, loss, elapsed = queue.get(timeout=0.2)
            except Exception:  # queue.Empty, or the queue closed at the end
                continue
            key = (seed, variant)
            log.advance(step - last_step.get(key, 0))
            last_step[key] = step
            log.line(f"seed {seed} {variant:8s} step {step:5d}/{config.steps}  loss "
                     f"{loss:.4f}  ({elapsed:.0f} s)")

    listener = threading.Thread(target=listen, daemon=True)
    listener.start()
    try:
        with context.Pool(min(jobs, len(todo)), initializer=_init_worker,
                          initargs=(arrays, config.as_dict(), queue)) as pool:
            for seed, variant, state, history, seconds in pool.imap_unordered(_train_task,
                                                                              todo):
                torch.save(state, out / network_file(seed, variant))
                losses[f"seed{seed}/{variant}"] = [round(float(v), 6) for v in history]
                times[f"seed{seed}/{variant}"] = round(seconds, 1)
                meta = _write_meta(out, config, tasks, command, source, started, previous,
                                   times, losses, jobs)
                log.line(f"seed {seed} {variant:8s} done in {seconds:.0f} s, last "
                         f"{max(1, config.steps // 10)} steps' mean loss "
                         f"{np.mean(history[-max(1, config.steps // 10):]):.4f}")
    finally:
        done.set()
        listener.join(timeout=5)
    log.line(f"done in {meta['train_time_s']:.0f} s; weights in {out}")
    return meta


@dataclass
class ShippedWeights:
    """Trained networks read back from a weights folder.

    Attributes
    ----------
    config : TrainConfig
    meta : dict
        ``weights.json`` as written by :func:`train_weights`.
    sigma_head : dict
        The σ̂ head's state dict.
    networks : dict
        ``{(seed, variant): state_dict}`` for every seed and trained variant.
    losses : dict
        ``losses.json`` (empty if missing).
    folder : Path
    """

    config: TrainConfig
    meta: dict
    sigma_head: dict
    networks: dict
    losses: dict
    folder: Path


def load_weights(folder=None, first_seed_only: bool = False) -> ShippedWeights:
    """Read a weights folder (default: the shipped one), checking every file's SHA-256.

    ``first_seed_only`` reads only the first training seed's networks.
    """
    folder = default_weights_dir() if folder is None else Path(folder)
    meta_path = folder / "weights.json"
    if not meta_path.is_file():
        raise FileNotFoundError(
            f"weights: no weights.json in {folder} (train with `hcp demo train --out DIR`)")
    meta = json.loads(meta_path.read_text())
    config = TrainConfig.from_dict(meta["config"])
    seeds = config.seeds[:1] if first_seed_only else config.seeds

    def read(name: str) -> dict:
        path = folder / name
        expected = meta["files"].get(name)
        if expected is not None and _sha256(path) != expected:
            raise ValueError(f"weights: {path} does not match the SHA-256 in weights.json")
        return torch.load(path, weights_only=True, map_location="cpu")

    networks = {(seed, name): read(network_file(seed, name))
                for seed in seeds for name in config.variants}
    losses_path = folder / "losses.json"
    losses = json.loads(losses_path.read_text()) if losses_path.is_file() else {}
    return ShippedWeights(config, meta, read("sigma_head.pt"), networks, losses, folder)


def total_size_mib(folder=None) -> float:
    """Size of every file in a weights folder, in MiB."""
    folder = default_weights_dir() if folder is None else Path(folder)
    return sum(p.stat().st_size for p in folder.iterdir() if p.is_file()) / 2**20
