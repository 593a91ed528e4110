"""Bundled data: the MotionBenchMaker Panda problems (dev split)."""
from torchtraj.data.mbm import MBMProblem, load_mbm_problems, mbm_families, stack_problems

__all__ = ["MBMProblem", "load_mbm_problems", "mbm_families", "stack_problems"]
