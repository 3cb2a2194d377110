"""The Dask engine of ``hcp calibrate`` (``--dask-local N`` / ``--dask-scheduler ADDRESS``)."""

from __future__ import annotations

import argparse
import logging
from typing import Any

import numpy as np

from hcp.cli._errors import CommandError

__all__ = ["DaskEngine"]


class DaskEngine:
    """Calibration on Dask (``--dask-local N`` / ``--dask-scheduler ADDRESS``): the workers read
    the scans, and the λ counts and the exact fit (fit_stream's pass per scan) run there."""

    def __init__(self, args: argparse.Namespace):
        if args.dask_local is not None and args.dask_local < 1:
            raise CommandError(f"--dask-local: needs at least 1 worker, got {args.dask_local}")
        try:
            import distributed

            from hcp.occ import distributed as hcp_distributed
        except ImportError:
            option = "--dask-local" if args.dask_local is not None else "--dask-scheduler"
            raise CommandError(f"{option}: needs Dask; pip install 'hcp-conformal[dask]'") from None
        self.module = hcp_distributed
        self.cluster = None
        if args.dask_local is not None:
            # Worker failures come back as this command's one-line error; the cluster's own
            # logging of them would repeat it with tracebacks. No dashboard; the scheduler's
            # HTTP server (always started) takes a free port rather than warning that 8787,
            # its default, is taken by another cluster.
            self.cluster = hcp_distributed.local_cluster(
                args.dask_local, silence_logs=logging.CRITICAL,
                scheduler_kwargs={"dashboard": False, "dashboard_address": ":0"},
            )
            self.client = distributed.Client(self.cluster, set_as_default=False)
            self.description = f"dask, {args.dask_local} local worker process(es)"
        else:
            try:
                self.client = distributed.Client(args.dask_scheduler, set_as_default=False,
                                                 timeout=30)
            except OSError as error:
                raise CommandError(
                    f"--dask-scheduler: cannot reach {args.dask_scheduler} ({error})"
                ) from None
            self.description = f"dask, scheduler {args.dask_scheduler}"
        self.arrays: Any = None

    def load(self, pairs, loader) -> None:
        self.arrays = self.module.scan_arrays(pairs, loader)

    def argmax_error_counts(self) -> tuple[np.ndarray, np.ndarray]:
        return self.module.dask_argmax_error_counts(self.arrays, client=self.client)

    def loss_curves(self, pairs, loader, loss):
        return self.module.dask_scan_loss_curves(pairs, loader, loss, client=self.client)

    def fit(self, estimator, progress: bool):
        return self.module.fit_dask(estimator, self.arrays, client=self.client,
                                    progress=progress)

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()
