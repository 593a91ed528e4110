"""Bundled data: the MotionBenchMaker problems of the Panda, UR5 and Fetch (dev split)."""
from torchtraj.data.mbm import MBM_ROBOTS, MBMProblem, load_mbm_problems, mbm_families, stack_problems

__all__ = ["MBMProblem", "load_mbm_problems", "mbm_families", "stack_problems", "MBM_ROBOTS"]
