"""Output folder of a run: the manifest and one ``.npz`` shard per batch.

``out_dir/manifest.json`` records what the shards were planned with: the normalized planner
config, the batch size, the problem set (count, sha256 fingerprint, source), the versions of the
libraries that decide the numbers and a hash of torchtraj's own source. A rerun whose manifest
differs in any of them is refused (`ManifestMismatch`) instead of mixing shards silently.

``out_dir/shard-NNNNNN.npz`` holds batch NNNNNN (problems ``NNNNNN * batch_size`` onwards, in
problem-set order): ``ids``, ``index`` (positions in the set), ``traj (b, T, n)``, ``success``,
``status`` (`torchtraj.Status` values, or ``ERROR_STATUS = -1`` where planning raised, then
``error`` holds the message and ``traj`` NaN), ``iterations``, ``qp_solves``, ``merit``,
``violation``, ``valid_start``, ``valid_goal``, the planner's ``time_*`` of the batch and the
task's ``wall``, ``cpu`` (seconds), ``pid``, ``host``. Each is written once, atomically (a temporary name then
``os.replace``): a shard that exists is complete, and a batch is planned again only while its
shard is missing or unreadable.
"""
from __future__ import annotations

import glob
import hashlib
import json
import os
import zipfile
from importlib import resources

import numpy as np

from torchtraj.distributed.problems import atomic_savez

__all__ = ["ManifestMismatch", "prepare_out_dir", "shard_path", "shard_complete", "write_shard", "load_results",
           "MANIFEST", "SHARD_KEYS"]

MANIFEST = "manifest.json"
FORMAT = 1
SHARD_KEYS = ("ids", "index", "traj", "success", "status", "iterations", "qp_solves", "merit", "violation",
              "valid_start", "valid_goal", "error")
# versions that do not change a plan's numbers: a difference is allowed
_NEUTRAL_VERSIONS = ("ray", "python")


class ManifestMismatch(ValueError):
    """The out_dir holds shards of a run with another config, batch size, problem set or versions."""


def source_hash() -> str:
    """sha256 of torchtraj's Python sources (a change of code is a change of results)."""
    root = resources.files("torchtraj")
    h = hashlib.sha256()
    for path in sorted(glob.glob(os.path.join(str(root), "**", "*.py"), recursive=True)):
        h.update(os.path.relpath(path, str(root)).encode())
        with open(path, "rb") as f:
            h.update(f.read())
    return h.hexdigest()


def make_manifest(config: dict, batch_size: int, problems, versions: dict) -> dict:
    return {"format": FORMAT, "config": config, "batch_size": int(batch_size),
            "problems": {"count": len(problems), "fingerprint": problems.fingerprint(), "source": problems.source},
            "versions": versions, "torchtraj_source": source_hash()}


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _differences(old: dict, new: dict) -> list[str]:
    out = []
    if old.get("format") != new["format"]:
        out.append(f"format {old.get('format')} -> {new['format']}")
    if old.get("config") != new["config"]:
        a, b = _flat(old.get("config") or {}), _flat(new["config"])
        out += [f"config {k} {a.get(k)!r} -> {b.get(k)!r}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
    if old.get("batch_size") != new["batch_size"]:
        out.append(f"batch_size {old.get('batch_size')} -> {new['batch_size']}")
    op, np_ = old.get("problems", {}), new["problems"]
    if (op.get("count"), op.get("fingerprint")) != (np_["count"], np_["fingerprint"]):
        out.append(f"problems {op.get('count')} ({op.get('source')}, {str(op.get('fingerprint'))[:12]}) -> "
                   f"{np_['count']} ({np_['source']}, {np_['fingerprint'][:12]})")
    ov, nv = old.get("versions", {}), new["versions"]
    out += [f"version of {k} {ov.get(k)} -> {nv.get(k)}" for k in sorted(set(ov) | set(nv))
            if k not in _NEUTRAL_VERSIONS and ov.get(k) != nv.get(k)]
    if old.get("torchtraj_source") != new["torchtraj_source"]:
        out.append("torchtraj source code changed")
    return out


def prepare_out_dir(out_dir: str, manifest: dict, overwrite: bool = False) -> None:
    """Create out_dir and its manifest, or check that the existing one matches.

    Raises:
        ManifestMismatch: out_dir holds a manifest of another run (the message lists the
            differences); with ``overwrite=True`` its shards and manifest are deleted instead.
    """
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, MANIFEST)
    if os.path.exists(path):
        with open(path, encoding="utf-8") as f:
            old = json.load(f)
        diff = _differences(old, manifest)
        if not diff:
            return
        if not overwrite:
            raise ManifestMismatch(f"out_dir: {out_dir!r} holds shards planned otherwise ({'; '.join(diff)}); "
                                   "use another out_dir, or overwrite=True (CLI: --overwrite) to delete them")
        for shard in glob.glob(os.path.join(out_dir, "shard-*.npz")):
            os.remove(shard)
    elif glob.glob(os.path.join(out_dir, "shard-*.npz")):
        raise ManifestMismatch(f"out_dir: {out_dir!r} holds shards but no {MANIFEST}: their config is unknown; "
                               "use another out_dir")
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(manifest, f, indent=1, sort_keys=True)
    os.replace(tmp, path)


def shard_path(out_dir: str, batch: int) -> str:
    return os.path.join(out_dir, f"shard-{batch:06d}.npz")


def shard_complete(path: str, ids: list[str]) -> bool:
    """The shard exists, reads, has every key and holds exactly these problem ids."""
    if not os.path.exists(path):
        return False
    try:
        with np.load(path, allow_pickle=False) as data:
            return all(k in data.files for k in SHARD_KEYS) and data["ids"].tolist() == list(ids)
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile):
        return False


def write_shard(path: str, arrays: dict) -> None:
    missing = [k for k in SHARD_KEYS if k not in arrays]
    if missing:
        raise ValueError(f"arrays: expected shard keys {list(SHARD_KEYS)}, missing {missing}")
    atomic_savez(path, arrays)


def load_results(out_dir: str, keys=None) -> dict:
    """All complete shards of a run, concatenated in problem-set order.

    Args:
        out_dir: the run's folder.
        keys: the per-problem keys to load (default all of `SHARD_KEYS`).

    Returns:
        dict of arrays (one row per planned problem), plus ``"missing"``: the positions of the
        problems without a shard yet.
    """
    path = os.path.join(out_dir, MANIFEST)
    if not os.path.exists(path):
        raise ValueError(f"out_dir: no {MANIFEST} in {out_dir!r} (not a torchtraj.distributed run)")
    with open(path, encoding="utf-8") as f:
        manifest = json.load(f)
    keys = list(SHARD_KEYS if keys is None else keys)
    if "index" not in keys:
        keys.append("index")
    parts = {k: [] for k in keys}
    for shard in sorted(glob.glob(os.path.join(out_dir, "shard-*.npz"))):
        try:
            with np.load(shard, allow_pickle=False) as data:
                for k in keys:
                    parts[k].append(data[k])
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as err:
            raise ValueError(f"out_dir: unreadable shard {shard!r} ({type(err).__name__}: {err}); "
                             "rerun plan_many on the same out_dir to plan its batch again") from None
    n = manifest["problems"]["count"]
    if not parts["index"]:
        return {"missing": np.arange(n)}
    out = {k: np.concatenate(v, 0) for k, v in parts.items()}
    order = np.argsort(out["index"], kind="stable")
    out = {k: v[order] for k, v in out.items()}
    out["missing"] = np.setdiff1d(np.arange(n), out["index"])
    return out
