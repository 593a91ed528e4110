"""Session fixtures of the test suite: robots in both dtypes, bundled problems, the scratch folder.

The shared problem factory is `tests/helpers/problems.py` (robots, worlds, planning problems);
helpers of single test files live beside it in `tests/helpers/`.
"""
from __future__ import annotations

import copy

import pytest
import torch

from tests.helpers import scratch
from tests.helpers.problems import _panda_cached, _tree_cached, panda64 as _panda64


@pytest.fixture(scope="session", autouse=True)
def _scratch_folder(tmp_path_factory):
    """The folder the helpers write URDFs and meshes into (pytest's, removed with its retention)."""
    scratch.set_root(tmp_path_factory.mktemp("torchtraj"))


@pytest.fixture(scope="session")
def panda64():
    """The bundled Panda, float64, parsed once (shared: do not modify)."""
    return _panda64()


@pytest.fixture(scope="session")
def panda32():
    """The bundled Panda, float32 (its default dtype), parsed once (shared: do not modify)."""
    return _panda_cached()


@pytest.fixture
def tree_robot():
    """A fresh float64 copy of the tree robot (prismatic root, two revolute branches, a mesh)."""
    return copy.deepcopy(_tree_cached()).to(torch.float64)


@pytest.fixture(scope="session")
def mbm_panda():
    """All bundled MotionBenchMaker Panda problems, float64."""
    from torchtraj.data import load_mbm_problems

    return load_mbm_problems(dtype=torch.float64)
