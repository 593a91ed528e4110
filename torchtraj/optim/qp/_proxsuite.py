"""proxsuite's ``proxqp``, loaded in its portable build so that QP solutions are bitwise reproducible.

proxsuite 0.8 ships one extension module in three builds (``proxsuite_pywrap``: SSE2,
``proxsuite_pywrap_avx2``, ``proxsuite_pywrap_avx512``), and ``import proxsuite`` loads the widest
one the CPU runs. In the AVX2 and AVX-512 builds the solution of a QP depends on where proxsuite's
internal buffers happen to lie in memory: the same dense QP solved from fresh copies of its arrays
30 times (6 random QPs, n 20-150, cold solve then ``update()`` + warm start) gave solutions up to
4.9e-15 (AVX2) and 3.8e-15 (AVX-512) apart, with inputs aligned to 64 bytes or not; the SSE2 build
gave 0 in all 180 (measured, proxsuite 0.8.0). The cause: Eigen's vectorized loops and reductions
first handle the elements before the first packet-aligned address one by one, so the summation
order follows the buffer's address modulo the packet size (32 / 64 bytes), and glibc's ``malloc``
only guarantees 16 bytes, which is the SSE2 packet. Through the SCO's accept / reject decisions
those last-bit differences grew to 3e-10 rad between two identical planner calls in one process.

So torchtraj loads the SSE2 build when it is the first to import proxsuite: ``proxsuite``'s
``__init__`` asks ``proxsuite.instructionset`` which build to load; a stand-in that reports no
AVX is put in ``sys.modules`` for that import only, then removed (a later
``import proxsuite.instructionset`` gets the real one). Every user of proxsuite in the process
(qpsolvers' proxqp, ``proxsuite.torch``) then gets the same build: proxsuite allows one build per
process (a second one aborts on nanobind's duplicate types). Where proxsuite was imported before
torchtraj (by the user, or by qpsolvers), its own choice stays and `PORTABLE` is False: QP
solutions are then reproducible to about 1e-14 only, and planner results to about 1e-9 rad.

``TORCHTRAJ_PROXSUITE=native`` (environment variable, read at import) keeps proxsuite's own
choice of build.
"""
from __future__ import annotations

import os
import sys
import types

__all__ = ["proxqp", "BUILD", "PORTABLE", "PORTABLE_BUILD"]

PORTABLE_BUILD = "proxsuite.proxsuite_pywrap"


def _import_portable():
    """``proxsuite``, with its SSE2 build if this is the process's first import of it."""
    if "proxsuite" in sys.modules or os.environ.get("TORCHTRAJ_PROXSUITE", "portable") == "native":
        import proxsuite

        return proxsuite
    standin = types.ModuleType("proxsuite.instructionset")
    standin.has_AVX512F = standin.has_AVX2 = lambda: False
    real = sys.modules.get("proxsuite.instructionset")
    sys.modules["proxsuite.instructionset"] = standin
    try:
        import proxsuite
    finally:
        if real is None:
            sys.modules.pop("proxsuite.instructionset", None)
        else:
            sys.modules["proxsuite.instructionset"] = real
    if getattr(proxsuite, "instructionset", None) is standin:  # `from . import instructionset` bound it
        del proxsuite.instructionset
    return proxsuite


def _build_name(module) -> str:
    sub = getattr(module, "_submodule", None)  # proxsuite 0.8's loaded build
    return getattr(sub, "__name__", "unknown")


_proxsuite = _import_portable()
proxqp = _proxsuite.proxqp
BUILD = _build_name(_proxsuite)  # the build of proxsuite this process runs
PORTABLE = BUILD == PORTABLE_BUILD  # True: QP solutions bitwise reproducible (module docstring)
