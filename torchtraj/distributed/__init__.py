"""Planning large problem sets on Ray: batched, resumable, with nothing lost when a worker dies.

`plan_many(problems, planner_config, out_dir, batch_size=32, address=None)` plans a problem set
(`ProblemSet`: the bundled MotionBenchMaker archive, a folder of MotionBenchMaker YAML files, or
a ``.npz`` tensor shard of generated problems) across Ray workers, one `torchtraj.Planner` per
worker process built once from a config that is data, one ``.npz`` output shard per batch
(`load_results` reads them back). The same from a shell::

    python -m torchtraj.distributed mbm runs/mbm --robot panda --batch-size 16 --set n_steps=12

Ray is an optional extra (``pip install -e ".[distributed]"``): this package imports without it
and `plan_many` raises an ImportError naming the extra when it needs Ray.
"""
from torchtraj.distributed.config import normalize_config, versions
from torchtraj.distributed.problems import ProblemSet, load_problems
from torchtraj.distributed.run import RunSummary, plan_many
from torchtraj.distributed.shards import ManifestMismatch, load_results
from torchtraj.distributed.worker import ERROR_STATUS, plan_batch

__all__ = [
    # running
    "plan_many",
    "RunSummary",
    "plan_batch",
    # problem sets
    "ProblemSet",
    "load_problems",
    # configs and outputs
    "normalize_config",
    "versions",
    "load_results",
    "ManifestMismatch",
    "ERROR_STATUS",
]
