"""torchtraj.distributed: problem sets as data, output shards, and plan_many on a real local Ray.

The Ray tests share one local Ray (`ray.init(num_cpus=2)`) per module, so its worker processes
(and the Planner each builds once) serve every test. Problems are tiny (a few MotionBenchMaker
problems with n_steps 6 and at most 4 SCO iterations, or free-space problems) so the module
takes seconds, most of it Ray's start and the workers' first Planner.
"""
from __future__ import annotations

import glob
import io
import os
import signal
import sys
import tarfile
import threading
import time
from importlib import resources

import numpy as np
import pytest
import torch

from torchtraj.collision.world import ObstacleKind, World
from torchtraj.distributed import (
    ERROR_STATUS,
    ManifestMismatch,
    ProblemSet,
    load_problems,
    load_results,
    normalize_config,
    plan_batch,
)
from torchtraj.distributed.run import import_ray
from torchtraj.distributed.shards import shard_path
from torchtraj.distributed.worker import get_planner

FREE_CONFIG = {"robot": "panda", "planner": {"n_steps": 6, "collision": None, "settings": {"max_iter": 4}}}


def _free_problems(n: int, seed: int = 0) -> ProblemSet:
    """n free-space problems between random configurations inside the Panda's limits."""
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor([-2.0, -1.2, -2.0, -2.6, -2.0, 0.8, -2.0], dtype=torch.float64)
    hi = torch.tensor([2.0, 1.2, 2.0, -0.8, 2.0, 3.0, 2.0], dtype=torch.float64)
    u = torch.rand(2, n, 7, generator=g, dtype=torch.float64)
    q = lo + (hi - lo) * u
    return ProblemSet([f"free/{i:03d}" for i in range(n)], q[0], q[1], None, source=f"free:{n}:{seed}")


@pytest.fixture(scope="module")
def mbm6():
    ps = ProblemSet.from_mbm("box")
    return ps.select(range(6))


# ---------------------------------------------------------------------- without Ray
def test_config_is_checked_and_normalized():
    a = normalize_config({"planner": {"n_steps": 6}})
    b = normalize_config({"robot": "panda", "planner": {"n_steps": 6, "collision": "spheres", "settings": {"max_iter": 50}}})
    assert a == b  # defaults spelled out or left out: the same config
    with pytest.raises(ValueError, match="n_step"):
        normalize_config({"planner": {"n_step": 6}})
    with pytest.raises(ValueError, match="max_iters"):
        normalize_config({"planner": {"settings": {"max_iters": 3}}})
    with pytest.raises(ValueError, match="robot"):
        normalize_config({"robot": "no_such_robot"})
    with pytest.raises(ValueError, match="unknown keys"):
        normalize_config({"robots": "panda"})
    with pytest.raises(TypeError, match="planner_config"):
        normalize_config(["panda"])


def test_package_imports_without_ray_and_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError
    with pytest.raises(ImportError, match=r"\.\[distributed\]"):
        import_ray()


def test_problem_shard_round_trip_keeps_everything(tmp_path, mbm6):
    path = tmp_path / "problems.npz"
    mbm6.save(path)
    back = ProblemSet.load(path)
    assert back.ids == mbm6.ids and back.fingerprint() == mbm6.fingerprint()
    assert torch.equal(back.start, mbm6.start) and torch.equal(back.goal, mbm6.goal)
    for f in ("kind", "size", "position", "quaternion", "mask"):
        assert torch.equal(getattr(back.world, f), getattr(mbm6.world, f))
    assert back.world.names == mbm6.world.names
    assert not glob.glob(str(tmp_path / ".*.tmp"))  # the temporary file was renamed


def test_problem_shard_holds_meshes_and_shared_worlds(tmp_path):
    verts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], dtype=np.float64) * 0.1
    world = World.from_obstacles([{"kind": "box", "size": [0.1, 0.2, 0.3], "position": [0.5, 0, 0.3]},
                                  {"kind": "mesh", "vertices": verts, "position": [0.4, 0.3, 0.2], "name": "m"}],
                                 dtype=torch.float64)
    ps = _free_problems(3)
    ps = ProblemSet(ps.ids, ps.start, ps.goal, world)  # one world shared by all three
    ps.save(tmp_path / "p.npz")
    back = ProblemSet.load(tmp_path / "p.npz")
    assert back.world.batch_size == 1 and back.world.kind[0, 1] == int(ObstacleKind.MESH)
    np.testing.assert_array_equal(back.world.mesh_vertices[0][1], verts)
    assert back.world.mesh_vertices[0][0] is None and back.fingerprint() == ps.fingerprint()
    assert back.select([2]).world.batch_size == 1


def test_problem_set_rejects_bad_input(tmp_path):
    ps = _free_problems(2)
    with pytest.raises(ValueError, match="ids"):
        ProblemSet(["a", "a"], ps.start, ps.goal)
    with pytest.raises(ValueError, match="goal"):
        ProblemSet(["a", "b"], ps.start, ps.goal[:1])
    np.savez(tmp_path / "bad.npz", start=np.zeros((2, 7)))
    with pytest.raises(ValueError, match="goal"):
        ProblemSet.load(tmp_path / "bad.npz")
    with pytest.raises(ValueError, match="problems"):
        load_problems(str(tmp_path / "nothing.txt"))


def _write_mbm_yaml(folder, numbers=("0001", "0003", "0005")):
    """Three bundled box problems written out as MotionBenchMaker YAML files under folder/box."""
    archive = resources.files("torchtraj.data").joinpath("mbm_panda", "problems_dev.tar.bz2")
    with archive.open("rb") as raw, tarfile.open(fileobj=io.BytesIO(raw.read()), mode="r:bz2") as tar:
        for m in tar.getmembers():
            base = os.path.basename(m.name)
            if m.name.startswith("problems/box_panda/") and base[-9:-5] in numbers:
                (folder / "box").mkdir(parents=True, exist_ok=True)
                (folder / "box" / base).write_bytes(tar.extractfile(m).read())


def test_yaml_folder_reads_like_the_bundled_archive(tmp_path, mbm6):
    _write_mbm_yaml(tmp_path)
    robot_joints = [f"panda_joint{i}" for i in range(1, 8)]
    ps = load_problems(str(tmp_path), joint_names=robot_joints)
    assert ps.ids == ["box/0001", "box/0003", "box/0005"]
    ref = mbm6.select([0, 1, 2])
    assert torch.equal(ps.start, ref.start) and torch.equal(ps.goal, ref.goal)
    K = ref.world.num_slots
    assert torch.equal(ps.world.position[:, :K], ref.world.position)
    with pytest.raises(ValueError, match="joint_names"):
        load_problems(str(tmp_path))


def test_a_problem_that_raises_gets_an_error_status_and_the_batch_goes_on():
    ps = _free_problems(3)
    start = ps.start.clone()
    start[1, 2] = float("nan")  # the Planner refuses NaN starts with a ValueError
    bad = ProblemSet(ps.ids, start, ps.goal)
    cfg = normalize_config(FREE_CONFIG)
    out = plan_batch(cfg, bad, 0)
    assert out["status"].tolist()[1] == ERROR_STATUS and "NaN" in out["error"][1]
    assert np.isnan(out["traj"][1]).all() and not out["success"][1]
    good = plan_batch(cfg, ps.select([0, 2]), 0)
    for k in ("traj", "status", "success", "iterations"):  # the others planned as on their own
        np.testing.assert_array_equal(out[k][[0, 2]], good[k])
    assert out["error"][0] == "" and out["status"][0] >= 0


def test_problems_of_another_robot_are_refused_before_planning(tmp_path):
    from torchtraj.distributed import plan_many

    ps = _free_problems(2)
    six = ProblemSet(ps.ids, ps.start[:, :6], ps.goal[:, :6])
    with pytest.raises(ValueError, match="7 joints"):
        plan_many(six, FREE_CONFIG, tmp_path / "run", progress=False)
    renamed = ProblemSet(ps.ids, ps.start, ps.goal, joint_names=[f"j{i}" for i in range(7)])
    with pytest.raises(ValueError, match="robot's order"):
        plan_many(renamed, FREE_CONFIG, tmp_path / "run", progress=False)
    assert not os.path.exists(tmp_path / "run")  # refused before anything was written
    with pytest.raises(ValueError, match="batch_size"):
        plan_many(ps, FREE_CONFIG, tmp_path / "run", batch_size=0)


# ---------------------------------------------------------------------- with a local Ray
@pytest.fixture(scope="module")
def ray_local():
    ray = pytest.importorskip("ray")
    if not ray.is_initialized():
        ray.init(num_cpus=2, include_dashboard=False, logging_level="warning")
    yield ray
    ray.shutdown()


def _plan_many(*args, **kwargs):
    from torchtraj.distributed import plan_many

    return plan_many(*args, progress=False, **kwargs)


def _one_process(config, ps: ProblemSet, batch_size: int) -> list[dict]:
    """The plain loop: the same batches planned one after another by one Planner in this process."""
    planner = get_planner(normalize_config(config))  # a plain Planner, built once per config in this process
    out = []
    for s in range(0, len(ps), batch_size):
        b = ps.select(range(s, min(s + batch_size, len(ps))))
        with torch.no_grad():
            r = planner(b.start, b.goal, b.world)
        out.append(r)
    return out


@pytest.mark.parametrize("backend", ["dense", "clarabel"])
def test_plan_many_gives_what_one_process_gives(ray_local, tmp_path, mbm6, backend):
    config = {"robot": "panda", "planner": {"n_steps": 6, "settings": {"max_iter": 4, "qp": {"backend": backend}}}}
    problems = mbm6.select(range(4))
    summary = _plan_many(problems, config, tmp_path / "run", batch_size=2)
    assert summary.done == summary.planned == 4 and not summary.failed_batches and summary.errors == 0
    res = load_results(tmp_path / "run")
    assert res["ids"].tolist() == problems.ids and len(res["missing"]) == 0
    ref = _one_process(config, problems, 2)  # the same batch composition
    traj = torch.cat([r.traj for r in ref]).numpy()
    if backend == "clarabel":
        # deterministic QPs: the distributed run gives the one-process numbers to the last bit
        np.testing.assert_array_equal(res["traj"], traj)
    else:
        # proxsuite's dense path is not bitwise repeatable within one process either (measured:
        # the same call repeated differs by 1e-13 to 6e-11 at this size), whatever the process
        np.testing.assert_allclose(res["traj"], traj, rtol=0, atol=1e-8)
    assert res["success"].tolist() == torch.cat([r.success for r in ref]).tolist()
    assert res["status"].tolist() == torch.cat([r.status for r in ref]).tolist()
    assert res["iterations"].tolist() == torch.cat([r.iterations for r in ref]).tolist()
    assert summary.success == int(res["success"].sum()) and 0 < summary.problems_per_s < float("inf")
    assert "problems/s" in str(summary) and "success" in str(summary)


def test_rerun_plans_only_what_has_no_complete_shard(ray_local, tmp_path):
    ps = _free_problems(8)
    out = tmp_path / "run"
    first = _plan_many(ps, FREE_CONFIG, out, batch_size=2)
    assert first.planned == 8 and len(glob.glob(str(out / "shard-*.npz"))) == 4
    kept = {b: os.stat(shard_path(str(out), b)).st_mtime_ns for b in (0, 3)}
    before = load_results(out)
    # an interrupted run: batch 1 never written, batch 2 cut off mid-write by a crash outside the
    # atomic rename (a truncated file under the final name), and a stale temporary file
    os.remove(shard_path(str(out), 1))
    data = open(shard_path(str(out), 2), "rb").read()
    open(shard_path(str(out), 2), "wb").write(data[: len(data) // 2])
    (out / ".shard-000001.npz.123.abcd.tmp").write_bytes(b"partial")
    seen = tmp_path / "seen"
    seen.mkdir()

    def record(batch, pid):
        open(os.path.join(str(seen), f"{batch}-{pid}"), "w").close()

    second = _plan_many(ps, FREE_CONFIG, out, batch_size=2, on_batch_start=record)
    assert sorted(int(f.split("-")[0]) for f in os.listdir(seen)) == [1, 2]  # only those were planned
    assert second.planned == 4 and second.skipped == 4 and second.done == 8
    assert {b: os.stat(shard_path(str(out), b)).st_mtime_ns for b in (0, 3)} == kept  # untouched
    after = load_results(out)
    assert after["ids"].tolist() == ps.ids
    np.testing.assert_array_equal(after["traj"], before["traj"])
    # nothing left to do: no Ray task at all
    third = _plan_many(ps, FREE_CONFIG, out, batch_size=2, on_batch_start=record)
    assert third.planned == 0 and third.skipped == 8 and len(os.listdir(seen)) == 2


def test_rerun_with_another_config_is_refused(ray_local, tmp_path):
    ps = _free_problems(4)
    out = tmp_path / "run"
    _plan_many(ps, FREE_CONFIG, out, batch_size=2)
    other = {"robot": "panda", "planner": {"n_steps": 7, "collision": None, "settings": {"max_iter": 4}}}
    with pytest.raises(ManifestMismatch, match="n_steps 6 -> 7"):
        _plan_many(ps, other, out, batch_size=2)
    with pytest.raises(ManifestMismatch, match="batch_size 2 -> 4"):
        _plan_many(ps, FREE_CONFIG, out, batch_size=4)
    with pytest.raises(ManifestMismatch, match="problems"):
        _plan_many(_free_problems(4, seed=1), FREE_CONFIG, out, batch_size=2)
    redo = _plan_many(ps, other, out, batch_size=2, overwrite=True)
    assert redo.planned == 4 and load_results(out)["traj"].shape == (4, 7, 7)


def test_a_worker_killed_mid_batch_loses_and_duplicates_nothing(ray_local, tmp_path):
    ps = _free_problems(8, seed=2)
    marks = tmp_path / "marks"
    marks.mkdir()
    marks_dir = str(marks)

    def slow_first_attempt(batch, pid):
        # every attempt leaves "<batch>-<pid>"; the first attempt of batch 1 then waits to be killed
        import os
        import time

        first = not any(f.startswith(f"{batch}-") for f in os.listdir(marks_dir))
        open(os.path.join(marks_dir, f"{batch}-{pid}"), "w").close()
        if batch == 1 and first:
            time.sleep(120)

    result = {}
    runner = threading.Thread(target=lambda: result.setdefault("summary", _plan_many(
        ps, FREE_CONFIG, tmp_path / "run", batch_size=2, on_batch_start=slow_first_attempt, max_retries=2)))
    runner.start()
    deadline = time.monotonic() + 120
    victim = None
    while victim is None and time.monotonic() < deadline:
        found = [f for f in os.listdir(marks_dir) if f.startswith("1-")]
        victim = int(found[0].split("-")[1]) if found else None
        time.sleep(0.05)
    assert victim is not None, "batch 1 never started"
    assert victim != os.getpid()
    os.kill(victim, signal.SIGKILL)
    runner.join(timeout=180)
    assert not runner.is_alive()
    summary = result["summary"]
    assert not summary.failed_batches and summary.done == 8
    attempts = sorted(f for f in os.listdir(marks_dir) if f.startswith("1-"))
    assert len(attempts) == 2  # killed once, retried once
    res = load_results(tmp_path / "run")
    ids = res["ids"].tolist()
    assert sorted(ids) == sorted(ps.ids) and len(ids) == len(set(ids)) == 8  # each problem exactly once
    with np.load(shard_path(str(tmp_path / "run"), 1)) as shard:
        assert int(shard["pid"]) != victim  # batch 1 came from the retry, on another worker process
    assert len(glob.glob(str(tmp_path / "run" / "shard-*.npz"))) == 4
    assert not glob.glob(str(tmp_path / "run" / ".*.tmp"))


def test_cli_plans_a_problem_shard_and_resumes(ray_local, tmp_path, capsys):
    from torchtraj.distributed.__main__ import main

    _free_problems(4, seed=3).save(tmp_path / "problems.npz")
    argv = [str(tmp_path / "problems.npz"), str(tmp_path / "run"), "--batch-size", "2", "--no-progress",
            "--set", "n_steps=6", "--set", "collision=null", "--set", "settings.max_iter=4"]
    assert main(argv) == 0
    first = capsys.readouterr().out
    assert "4/4 problems" in first and "problems/s" in first and "success" in first
    assert main(argv) == 0
    assert "(4 resumed from earlier shards)" in capsys.readouterr().out
    res = load_results(tmp_path / "run")
    assert res["ids"].tolist() == [f"free/{i:03d}" for i in range(4)] and res["traj"].shape == (4, 6, 7)
    with pytest.raises(ManifestMismatch):
        main(argv[:-1] + ["settings.max_iter=5"])


def test_a_batch_that_fails_is_reported_without_a_shard_and_a_rerun_completes_it(ray_local, tmp_path):
    ps = _free_problems(6, seed=4)
    flag = str(tmp_path / "failed-once")

    def fail_batch_1_once(batch, pid):
        # an exception outside the planner (not a worker death): not retried by Ray
        import os

        if batch == 1 and not os.path.exists(flag):
            open(flag, "w").close()
            raise RuntimeError("injected failure")

    out = tmp_path / "run"
    first = _plan_many(ps, FREE_CONFIG, out, batch_size=2, on_batch_start=fail_batch_1_once)
    assert [b for b, _ in first.failed_batches] == [1] and "injected failure" in first.failed_batches[0][1]
    assert first.done == first.planned == 4 and not os.path.exists(shard_path(str(out), 1))
    assert load_results(out)["missing"].tolist() == [2, 3]
    second = _plan_many(ps, FREE_CONFIG, out, batch_size=2, on_batch_start=fail_batch_1_once)
    assert second.planned == 2 and second.skipped == 4 and not second.failed_batches and second.done == 6


def test_plan_many_plans_a_folder_of_yaml_problems(ray_local, tmp_path, mbm6):
    _write_mbm_yaml(tmp_path / "yaml", ("0001", "0003"))
    config = {"robot": "panda", "planner": {"n_steps": 6, "settings": {"max_iter": 4, "qp": {"backend": "clarabel"}}}}
    summary = _plan_many(str(tmp_path / "yaml"), config, tmp_path / "run", batch_size=2)
    assert summary.done == 2 and not summary.failed_batches
    res = load_results(tmp_path / "run")
    assert res["ids"].tolist() == ["box/0001", "box/0003"]
    ref = _one_process(config, mbm6.select([0, 1]), 2)[0]  # the same problems from the bundled archive
    np.testing.assert_array_equal(res["traj"], ref.traj.numpy())
