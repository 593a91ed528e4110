"""The planner configuration as data, and the planner each worker process builds from it once.

A config is a JSON-able dict::

    {"robot": "panda",                      # a loader of torchtraj.robots, or
                                            # {"urdf": path, "srdf": path, "joint_names": [...]}
     "planner": {"n_steps": 12,             # keyword arguments of torchtraj.Planner
                 "collision": "spheres",
                 "settings": {"max_iter": 20, "qp": {"backend": "dense"}}},  # SCOSettings fields
     "dtype": "float64",                    # of the plans (default float64)
     "threads": 1}                          # torch threads per worker process (default 1)

`normalize_config` checks it at the public boundary and fills the defaults, so that two configs
that build the same planner compare equal (the run's manifest keeps the normalized one).
"""
from __future__ import annotations

import copy
import dataclasses
import inspect
import json
import os
import platform
from importlib import metadata

import torch

from torchtraj.kinematics import robots
from torchtraj.kinematics.robot import Robot
from torchtraj.optim.sco import SCOSettings
from torchtraj.planner import Planner

__all__ = ["normalize_config", "build_planner", "config_key", "versions", "robot_names"]

_DTYPES = {"float32": torch.float32, "float64": torch.float64}
_TOP_KEYS = ("robot", "planner", "dtype", "threads")


def robot_names() -> list[str]:
    """The bundled robots a config may name (the loaders of `torchtraj.robots`)."""
    return sorted(n for n in getattr(robots, "__all__", dir(robots))
                  if n.islower() and not n.startswith("_") and callable(getattr(robots, n, None)))


# not data (terms are code) or not used (workers plan without gradients)
_NOT_CONFIG = {"self", "robot", "terms", "backward", "adjoint"}


def _planner_defaults() -> dict:
    """Planner's keyword arguments and their defaults (from its signature)."""
    return {k: p.default for k, p in inspect.signature(Planner.__init__).parameters.items() if k not in _NOT_CONFIG}


def _planner_keywords() -> set[str]:
    return set(_planner_defaults())


def normalize_config(config) -> dict:
    """The checked config with its defaults filled in (a new dict; see the module doc).

    Raises:
        TypeError / ValueError naming the key, with the accepted values.
    """
    if not isinstance(config, dict):
        raise TypeError(f"planner_config: expected a dict with keys {_TOP_KEYS}, received {type(config).__name__}")
    unknown = sorted(set(config) - set(_TOP_KEYS))
    if unknown:
        raise ValueError(f"planner_config: unknown keys {unknown}; expected among {list(_TOP_KEYS)}")
    cfg = copy.deepcopy(config)
    robot = cfg.get("robot", "panda")
    if isinstance(robot, str):
        if robot not in robot_names():
            raise ValueError(f"planner_config['robot']: expected one of {robot_names()} or "
                             f"{{'urdf': path, 'srdf': path}}, received {robot!r}")
    elif isinstance(robot, dict):
        if "urdf" not in robot or set(robot) - {"urdf", "srdf", "joint_names", "fixed_positions"}:
            raise ValueError(f"planner_config['robot']: expected keys 'urdf' (required), 'srdf', 'joint_names', "
                             f"'fixed_positions', received {sorted(robot)}")
        robot = dict(robot, urdf=os.path.abspath(robot["urdf"]))
        if robot.get("srdf"):
            robot["srdf"] = os.path.abspath(robot["srdf"])
    else:
        raise TypeError(f"planner_config['robot']: expected a name or a dict, received {type(robot).__name__}")
    planner = dict(cfg.get("planner", {}) or {})
    bad = sorted(set(planner) - _planner_keywords())
    if bad:
        raise ValueError(f"planner_config['planner']: unknown Planner arguments {bad}; expected among "
                         f"{sorted(_planner_keywords())} ('terms' are code, and workers plan without gradients)")
    # defaults filled in, so that a config that spells out a default equals one that leaves it out
    planner = {**{k: v for k, v in _planner_defaults().items() if k != "settings"}, **planner}
    if not isinstance(planner.get("collision", "spheres"), (str, type(None))):
        raise TypeError("planner_config['planner']['collision']: expected 'spheres', 'fcl' or None (a name)")
    settings = dict(planner.get("settings", {}) or {})
    fields = {f.name for f in dataclasses.fields(SCOSettings)}
    bad = sorted(set(settings) - fields)
    if bad:
        raise ValueError(f"planner_config['planner']['settings']: unknown SCOSettings fields {bad}; expected among {sorted(fields)}")
    if "qp" in settings and not isinstance(settings["qp"], dict):
        raise TypeError("planner_config['planner']['settings']['qp']: expected a dict of QPSettings fields")
    # filled-in settings, so that {} and the explicit defaults compare equal
    built = _settings(settings)
    planner["settings"] = {f.name: getattr(built, f.name) for f in dataclasses.fields(built) if f.name != "qp"}
    planner["settings"]["qp"] = dataclasses.asdict(built.qp)
    dtype = cfg.get("dtype", "float64")
    if dtype not in _DTYPES:
        raise ValueError(f"planner_config['dtype']: expected one of {sorted(_DTYPES)}, received {dtype!r}")
    threads = cfg.get("threads", 1)
    if not isinstance(threads, int) or threads < 1:
        raise ValueError(f"planner_config['threads']: expected an int >= 1, received {threads!r}")
    out = {"robot": robot, "planner": planner, "dtype": dtype, "threads": threads}
    try:
        json.dumps(out, allow_nan=True)
    except TypeError as err:
        raise TypeError(f"planner_config: expected JSON-able values (numbers, strings, lists, dicts): {err}") from None
    return out


def _settings(settings: dict) -> SCOSettings:
    base = SCOSettings()
    qp = settings.get("qp")
    rest = {k: v for k, v in settings.items() if k != "qp"}
    try:
        return dataclasses.replace(base, **rest, qp=dataclasses.replace(base.qp, **(qp or {})))
    except TypeError as err:
        raise ValueError(f"planner_config['planner']['settings']: {err}") from None


def config_key(config: dict) -> str:
    """A canonical string of a normalized config (equal configs, equal keys)."""
    return json.dumps(config, sort_keys=True, allow_nan=True)


def build_robot(config: dict, load_geometry: bool = True) -> Robot:
    """The config's robot (float32; ``load_geometry=False``: kinematics only, for its joint names)."""
    spec = config["robot"]
    if isinstance(spec, str):
        loader = getattr(robots, spec)
        if not load_geometry and "load_geometry" in inspect.signature(loader).parameters:
            return loader(load_geometry=False)
        return loader()
    return Robot.from_urdf(spec["urdf"], srdf=spec.get("srdf"), joint_names=spec.get("joint_names"),
                           fixed_positions=spec.get("fixed_positions"), load_geometry=load_geometry)


def build_planner(config: dict, robot: Robot | None = None) -> Planner:
    """The `Planner` of a normalized config, its robot in the config's dtype, with no backward pass.

    Args:
        robot: the config's robot already built (and in its dtype), to share it between planners.
    """
    robot = build_robot(config).to(_DTYPES[config["dtype"]]) if robot is None else robot
    kwargs = dict(config["planner"])
    kwargs["settings"] = _settings(kwargs.get("settings", {}))
    kwargs["backward"] = "none"
    return Planner(robot, **kwargs)


def dtype_of(config: dict) -> torch.dtype:
    return _DTYPES[config["dtype"]]


def _version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def versions() -> dict:
    """Versions that decide the numbers a plan gives: python, torch, torchtraj, proxsuite, numpy, ray."""
    out = {"python": platform.python_version(), "torch": torch.__version__}
    for dist in ("torchtraj", "proxsuite", "numpy", "ray", "pytorch-kinematics", "python-fcl", "clarabel"):
        out[dist] = _version(dist)
    return out
