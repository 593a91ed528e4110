"""`plan_many`: plan a problem set across Ray workers, one shard per batch, resumable.

The driver (this process) splits the set into batches of ``batch_size`` problems in set order,
skips the batches whose shard is already complete, and keeps at most ``num_workers`` batches in
flight as Ray tasks (`torchtraj.distributed.worker.plan_batch`). Each finished task's arrays come
back to the driver, which writes the batch's shard atomically: workers need no shared file system
(a cluster's nodes only need torchtraj installed), a batch is written once by one process, and a
task that Ray re-ran after its worker died writes nothing twice (its first attempt returned
nothing). Tasks rather than actors: Ray retries a task whose worker process died
(``max_retries``, on system failures only, never on exceptions of the planner, which the
worker turns into per-problem ``ERROR_STATUS`` rows), on any live worker; an actor would need
``max_restarts`` and ``max_task_retries`` and would pin a batch to a restarting process.
"""
from __future__ import annotations

import collections
import dataclasses
import os
import time

import numpy as np

from torchtraj.distributed.config import build_robot, normalize_config, versions
from torchtraj.distributed.problems import ProblemSet, load_problems
from torchtraj.distributed.shards import (
    load_results,
    make_manifest,
    prepare_out_dir,
    shard_complete,
    shard_path,
    write_shard,
)
from torchtraj.distributed.worker import ERROR_STATUS, plan_batch

__all__ = ["plan_many", "RunSummary", "import_ray"]


def import_ray():
    """``ray``, or an ImportError that names the extra to install."""
    try:
        import ray
    except ImportError as err:
        raise ImportError("torchtraj.distributed needs Ray: pip install -e \".[distributed]\" "
                          f"(or pip install ray) ({err})") from None
    return ray


@dataclasses.dataclass
class RunSummary:
    """What a `plan_many` call did.

    Attributes:
        out_dir: the run's folder.
        problems: problems in the set.
        planned: problems planned by this call (the others had a shard already or failed).
        skipped: problems whose shard was already complete (resume).
        done: problems with a shard now (all calls together).
        success: successful problems among ``done``.
        errors: problems among ``done`` whose planning raised (``ERROR_STATUS``).
        failed_batches: ``(batch, message)`` of batches that failed after all Ray retries
            (no shard: a rerun plans them).
        wall_s: seconds of this call, Ray start excluded.
        workers: batches kept in flight (one per worker).
    """

    out_dir: str
    problems: int
    planned: int
    skipped: int
    done: int
    success: int
    errors: int
    failed_batches: list
    wall_s: float
    workers: int

    @property
    def problems_per_s(self) -> float:
        return self.planned / self.wall_s if self.wall_s > 0 else float("nan")

    @property
    def success_rate(self) -> float:
        return self.success / self.done if self.done else float("nan")

    def __str__(self) -> str:
        return (f"{self.done}/{self.problems} problems planned in {self.out_dir} ({self.skipped} resumed from "
                f"earlier shards); this run: {self.planned} problems in {self.wall_s:.1f} s on {self.workers} "
                f"workers = {self.problems_per_s:.2f} problems/s; success {self.success_rate:.1%}"
                f" ({self.success}/{self.done}), {self.errors} errors, {len(self.failed_batches)} failed batches")


def _joint_names(config: dict, problems) -> list[str] | None:
    """The robot's joint order, for sources read by joint name (YAML folders)."""
    if isinstance(problems, (str, os.PathLike)) and os.path.isdir(os.fspath(problems)):
        return list(build_robot(config, load_geometry=False).joint_names)
    return None


def _check_against_robot(config: dict, pset: ProblemSet) -> None:
    """Problems of another robot are refused here, not turned into N error rows by the workers."""
    robot = build_robot(config, load_geometry=False)
    if pset.start.shape[1] != robot.n:
        raise ValueError(f"problems: expected start and goal of {robot.n} joints ({robot.joint_names}) for the "
                         f"config's robot, received {pset.start.shape[1]}")
    if pset.joint_names is not None and list(pset.joint_names) != list(robot.joint_names):
        raise ValueError(f"problems: expected joints in the robot's order {list(robot.joint_names)}, "
                         f"received {pset.joint_names}")


def plan_many(problems, planner_config: dict, out_dir: str | os.PathLike, batch_size: int = 32,
              address: str | None = None, num_workers: int | None = None, num_cpus: int | None = None,
              max_retries: int = 3, progress: bool = True, overwrite: bool = False, on_batch_start=None,
              runtime_env: dict | None = None) -> RunSummary:
    """Plan a problem set on Ray workers and write one ``.npz`` shard per batch into ``out_dir``.

    Args:
        problems: a `ProblemSet`, a list of `torchtraj.data.MBMProblem`, ``"mbm"`` /
            ``"mbm:box,cage"`` (bundled), a ``.npz`` problem shard, or a folder of
            MotionBenchMaker YAML files (see `load_problems`).
        planner_config: ``{"robot": "panda", "planner": {Planner keyword arguments}, "dtype":
            "float64", "threads": 1}`` (see `torchtraj.distributed.config`); each worker process
            builds its `Planner` from it once.
        out_dir: the run's folder (created); a rerun with the same folder plans only the batches
            without a complete shard, and refuses (`ManifestMismatch`) if the config, batch size,
            problem set or versions differ from the manifest there.
        batch_size: problems per task (one `Planner` call each).
        address: None to start a local Ray (or use the one this process already started), else a
            cluster's address (``"auto"``, ``"ray://head:10001"``).
        num_workers: batches planned at once (default: as many as the cluster's CPUs / threads
            allow, with as many more queued).
        num_cpus: CPUs of a local Ray started here (default: all).
        max_retries: Ray retries of a task whose worker died.
        progress: show a tqdm bar (if tqdm is installed).
        overwrite: delete the shards of another run in out_dir instead of refusing.
        on_batch_start: optional picklable ``f(batch_index, pid)`` run in the worker before each
            batch (logging, heartbeats, fault injection in tests).
        runtime_env: Ray runtime environment of a Ray started here (e.g. to ship code to a cluster).

    Returns:
        a `RunSummary` (``str()`` of it is the end summary: problems/s, success rate).
    """
    if not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size: expected an int >= 1, received {batch_size!r}")
    if num_workers is not None and (not isinstance(num_workers, int) or num_workers < 1):
        raise ValueError(f"num_workers: expected an int >= 1 or None, received {num_workers!r}")
    if not isinstance(max_retries, int) or max_retries < 0:
        raise ValueError(f"max_retries: expected an int >= 0, received {max_retries!r}")
    cfg = normalize_config(planner_config)
    pset: ProblemSet = load_problems(problems, joint_names=_joint_names(cfg, problems))
    _check_against_robot(cfg, pset)
    out_dir = os.fspath(out_dir)
    N = len(pset)
    batches = [list(range(s, min(s + batch_size, N))) for s in range(0, N, batch_size)]
    prepare_out_dir(out_dir, make_manifest(cfg, batch_size, pset, versions()), overwrite=overwrite)
    todo = [b for b, idx in enumerate(batches)
            if not shard_complete(shard_path(out_dir, b), [pset.ids[i] for i in idx])]
    skipped = N - sum(len(batches[b]) for b in todo)
    failed, planned, workers = [], 0, 0
    t0 = time.perf_counter()
    if todo:
        ray = import_ray()
        started = False
        if not ray.is_initialized():
            kwargs = {"include_dashboard": False, "logging_level": "warning"}
            if address is None and num_cpus is not None:
                kwargs["num_cpus"] = int(num_cpus)
            ray.init(address=address, runtime_env=runtime_env, **kwargs)
            started = True
        try:
            threads = cfg["threads"]
            workers = num_workers or max(1, int(ray.cluster_resources().get("CPU", 1) // threads))
            # given num_workers: exactly that many batches at once; by default twice the cluster's
            # slots, so a worker finds its next batch queued while the driver writes the last one
            # (Ray runs no more at once than the CPUs allow)
            in_flight = num_workers or 2 * workers
            task = ray.remote(num_cpus=threads, max_retries=max_retries, retry_exceptions=False)(plan_batch)
            cfg_ref = ray.put(cfg)
            bar = _progress(progress, N, skipped)
            t0 = time.perf_counter()
            pending, queue = {}, collections.deque(todo)
            while queue or pending:
                while queue and len(pending) < in_flight:
                    b = queue.popleft()
                    ref = task.remote(cfg_ref, pset.select(batches[b]), b, on_batch_start)
                    pending[ref] = b
                ready, _ = ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    b = pending.pop(ref)
                    ids = [pset.ids[i] for i in batches[b]]
                    try:
                        arrays = ray.get(ref)
                    except ray.exceptions.RayError as err:  # retries exhausted: no shard, a rerun plans it
                        failed.append((b, _message(err)))
                        continue
                    if arrays["ids"].tolist() != ids:  # never write a shard under the wrong name
                        failed.append((b, "the task returned other problem ids"))
                        continue
                    path = shard_path(out_dir, b)
                    if not shard_complete(path, ids):  # written once: another run may have finished it
                        write_shard(path, dict(arrays, index=np.array(batches[b], dtype=np.int64)))
                    planned += len(ids)
                    if bar is not None:
                        bar.update(len(ids))
            if bar is not None:
                bar.close()
        finally:
            if started:
                ray.shutdown()
    wall = time.perf_counter() - t0
    res = load_results(out_dir, keys=["success", "status"])
    done = len(res.get("index", []))
    return RunSummary(out_dir=out_dir, problems=N, planned=planned, skipped=skipped, done=done,
                      success=int(res["success"].sum()) if done else 0,
                      errors=int((res["status"] == ERROR_STATUS).sum()) if done else 0,
                      failed_batches=failed, wall_s=wall, workers=workers)


def _message(err: Exception) -> str:
    """A Ray error in one line: the worker's own exception where there is one."""
    cause = getattr(err, "cause", None)
    if isinstance(cause, BaseException):
        return f"{type(cause).__name__}: {cause}"[:500]
    lines = [ln for ln in str(err).splitlines() if ln.strip()]
    return f"{type(err).__name__}: {lines[-1] if lines else ''}"[:500]


def _progress(enabled: bool, total: int, initial: int):
    if not enabled:
        return None
    try:
        from tqdm.auto import tqdm
    except ImportError:
        return None
    return tqdm(total=total, initial=initial, unit="problem", desc="planning", smoothing=0.1)
