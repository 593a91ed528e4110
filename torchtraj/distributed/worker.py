"""Planning one batch: the code a worker runs (plain Python, no Ray: the one-process loop runs it too).

Each worker process builds its `Planner` once per config and keeps it (`_PLANNERS`): Ray reuses a
worker process for many tasks, so the robot, its sphere cover and the collision model are loaded
once per process, not once per batch. A task, not an actor, carries each batch: tasks are retried
by Ray on a system failure (the worker process dies) by default, on any live worker, with no
actor state to restore; the cache is only an optimization, rebuilt by a fresh process.
"""
from __future__ import annotations

import os
import socket
import time
import traceback

import numpy as np
import torch

from torchtraj.distributed.config import build_planner, build_robot, config_key, dtype_of
from torchtraj.distributed.problems import ProblemSet

__all__ = ["plan_batch", "ERROR_STATUS", "get_planner"]

# status of a problem whose planning raised (the torchtraj.Status values are >= 0)
ERROR_STATUS = -1

_PLANNERS: dict = {}
_ROBOTS: dict = {}  # robots outlive configs: a sweep of planner settings loads the URDF once


def get_planner(config: dict):
    """This process's planner for a normalized config, built on first use."""
    key = config_key(config)
    if key not in _PLANNERS:
        torch.set_num_threads(config["threads"])
        rkey = config_key({"robot": config["robot"], "dtype": config["dtype"]})
        if rkey not in _ROBOTS:
            _ROBOTS[rkey] = build_robot(config).to(dtype_of(config))
        _PLANNERS[key] = build_planner(config, robot=_ROBOTS[rkey])
    return _PLANNERS[key]


def _plan(planner, batch: ProblemSet, dtype) -> dict:
    with torch.no_grad():
        r = planner(batch.start.to(dtype), batch.goal.to(dtype),
                    None if batch.world is None else batch.world.to(dtype))
    return {
        "traj": r.traj.detach().cpu().double().numpy(),
        "success": r.success.cpu().numpy().astype(bool),
        "status": r.status.cpu().numpy().astype(np.int64),
        "iterations": r.iterations.cpu().numpy().astype(np.int64),
        "qp_solves": r.qp_solves.cpu().numpy().astype(np.int64),
        "merit": r.merit.detach().cpu().double().numpy(),
        "violation": r.violation.detach().cpu().double().numpy(),
        "valid_start": r.valid_start.cpu().numpy().astype(bool),
        "valid_goal": r.valid_goal.cpu().numpy().astype(bool),
        "error": np.array([""] * len(batch), dtype=str),
        **{f"time_{k}": np.array(float(v)) for k, v in r.timings.items()},
    }


def _failed(batch: ProblemSet, T: int, message: str) -> dict:
    B, n = batch.start.shape
    return {"traj": np.full((B, T, n), np.nan), "success": np.zeros(B, bool),
            "status": np.full(B, ERROR_STATUS, np.int64), "iterations": np.zeros(B, np.int64),
            "qp_solves": np.zeros(B, np.int64), "merit": np.full(B, np.nan), "violation": np.full(B, np.nan),
            "valid_start": np.zeros(B, bool), "valid_goal": np.zeros(B, bool),
            "error": np.array([message] * B, dtype=str)}


def _concat(parts: list[dict]) -> dict:
    keys = [k for k in parts[0] if not k.startswith("time_")]
    out = {k: np.concatenate([p[k] for p in parts], 0) for k in keys}
    for k in sorted({k for p in parts for k in p if k.startswith("time_")}):
        out[k] = np.array(sum(float(p.get(k, 0.0)) for p in parts))
    return out


def plan_batch(config: dict, batch: ProblemSet, batch_index: int, on_start=None) -> dict:
    """Plan one batch and return the arrays of its output shard.

    The whole batch is planned in one `Planner` call. If that call raises, each problem is planned
    alone, and those that still raise are recorded with status `ERROR_STATUS`, a NaN trajectory
    and the exception's last line in ``error``: the other problems keep their results.

    Args:
        config: a normalized config (`torchtraj.distributed.config.normalize_config`).
        batch: the batch's problems.
        batch_index: its number (kept in the shard).
        on_start: optional callable ``f(batch_index, pid)`` run first (logging, fault injection).

    Returns:
        dict of numpy arrays: ``ids``, ``traj (b, T, n)``, ``success``, ``status``, ``iterations``,
        ``qp_solves``, ``merit``, ``violation``, ``valid_start``, ``valid_goal``, ``error``,
        ``time_*`` (the planner's timings of the batch, s), ``wall`` and ``cpu`` (s, this call's
        wall-clock and this process's CPU time), ``pid``,
        ``host``, ``batch``.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    if on_start is not None:
        on_start(batch_index, os.getpid())
    planner = get_planner(config)
    dtype = dtype_of(config)
    try:
        out = _plan(planner, batch, dtype)
    except Exception:  # noqa: BLE001 - one bad problem must not lose the batch: isolate it below
        parts = []
        for i in range(len(batch)):
            one = batch.select([i])
            try:
                parts.append(_plan(planner, one, dtype))
            except Exception as err:  # noqa: BLE001 - recorded per problem, with its message
                last = traceback.format_exception_only(type(err), err)[-1].strip()
                parts.append(_failed(one, planner.n_steps, last[:500]))
        out = _concat(parts)
    out.update(ids=np.array(batch.ids, dtype=str), wall=np.array(time.perf_counter() - t0),
               cpu=np.array(time.process_time() - c0),
               pid=np.array(os.getpid()), host=np.array(socket.gethostname()), batch=np.array(int(batch_index)))
    return out
