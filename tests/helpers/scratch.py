"""The test session's scratch folder (URDFs and meshes the helpers write), made by
`tests/conftest.py` with pytest's ``tmp_path_factory``, so pytest owns and cleans it."""
from __future__ import annotations

import os

_ROOT: str | None = None


def set_root(path) -> None:
    global _ROOT
    _ROOT = os.fspath(path)


def folder(name: str) -> str:
    """``<session scratch>/<name>``, created on first use."""
    if _ROOT is None:
        raise RuntimeError("tests.helpers.scratch: the session folder is set by tests/conftest.py (run under pytest)")
    path = os.path.join(_ROOT, name)
    os.makedirs(path, exist_ok=True)
    return path
