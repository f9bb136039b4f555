"""Running a sweep on a Dask cluster.

A sweep's runs are numbered in a fixed order (``rats.sweep_runs``) and each one writes
``runs/<index>/metrics.json`` atomically into the shared output folder, so a cluster needs
no coordination beyond "each task runs some run indices": the workers only need the
``rats`` package and a folder they all see (a shared filesystem on a real cluster).

Recipe (a local cluster here; on a real one, pass your own ``Client``)::

    from dask.distributed import Client, LocalCluster
    import rats, rats.cluster

    with LocalCluster(n_workers=4, threads_per_worker=1) as cluster, Client(cluster) as client:
        summary = rats.cluster.sweep_on_dask(client, "scenarios/sweeps/small_debris.toml", "sweep-out")
    print(summary["summary"][0])

``summary`` is what ``rats.summarize_sweep`` returns; the folder is the same as
``rats sweep … --out sweep-out`` then ``rats sweep summarize sweep-out`` would leave.
"""

from __future__ import annotations

import os
from typing import Any, Dict, List, Optional, Sequence, Union

from . import summarize_sweep, sweep, sweep_runs

PathLike = Union[str, "os.PathLike[str]"]


def _run_batch(path: str, out: str, runs: List[int], backend: str) -> Dict[str, Any]:
    # One task: these run indices, one at a time (the cluster supplies the parallelism).
    return sweep(path, out, runs=runs, jobs=1, backend=backend, summarize=False)


def batches(indices: Sequence[int], per_task: int) -> List[List[int]]:
    """Splits run indices into tasks of ``per_task`` runs each (the last may be shorter)."""
    if per_task < 1:
        raise ValueError(f"per_task {per_task}: at least 1")
    idx = list(indices)
    return [idx[k : k + per_task] for k in range(0, len(idx), per_task)]


def sweep_on_dask(
    client: Any,
    path: PathLike,
    out: PathLike,
    *,
    per_task: int = 1,
    backend: str = "auto",
    plot: bool = True,
    runs: Optional[Sequence[int]] = None,
) -> Dict[str, Any]:
    """Runs the sweep file ``path`` on a ``dask.distributed.Client``: every run (or only
    ``runs``), ``per_task`` runs per task, into ``out``, then summarises the folder here.

    Finished runs are skipped, so calling it again after a failure only runs what is
    missing. Returns ``rats.summarize_sweep(out)`` plus ``tasks`` (each task's
    ``ran``/``skipped`` counts).
    """
    path, out = os.fspath(path), os.fspath(out)
    every = [r["index"] for r in sweep_runs(path)]
    chosen = every if runs is None else [int(k) for k in runs]
    os.makedirs(out, exist_ok=True)
    tasks = batches(chosen, per_task)
    futures = [client.submit(_run_batch, path, out, t, backend, pure=False) for t in tasks]
    done = client.gather(futures)
    result = summarize_sweep(out, plot=plot)
    result["tasks"] = done
    return result
