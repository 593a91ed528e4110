"""Action checks and seeding shared by the environments."""
from __future__ import annotations

from dataclasses import dataclass, field

import math

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding


def check_action(action, space: spaces.Box, name: str = "action") -> np.ndarray:
    """``action`` as a float64 array of ``space``'s shape, or a ValueError/TypeError saying what is wrong.

    Gymnasium leaves out-of-space actions to the environment; these environments refuse them
    (wrong shape, NaN/Inf, or a value outside ``[low, high]``) instead of silently clipping.
    """
    try:
        arr = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{name}: expected an array of shape {space.shape} within the action space, "
                        f"received {type(action).__name__}") from None
    if arr.shape != space.shape:
        raise ValueError(f"{name}: expected shape {space.shape}, received {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: expected finite values, received {arr.tolist()} (NaN or Inf)")
    low, high = space.low.astype(np.float64), space.high.astype(np.float64)
    if (arr < low).any() or (arr > high).any():
        raise ValueError(f"{name}: expected values in the action space [{space.low.min()}, {space.high.max()}], "
                         f"received values in [{arr.min()}, {arr.max()}]")
    return arr


def check_render_mode(render_mode, modes) -> None:
    """ValueError unless ``render_mode`` is None or one of ``modes``."""
    if render_mode is not None and render_mode not in modes:
        raise ValueError(f"render_mode: expected None or one of {list(modes)}, got {render_mode!r}")


def check_int(name: str, value, low: int, high: int | None = None, what: str = "") -> int:
    """``value`` as an int in ``[low, high]``, or a TypeError (not an int) / ValueError (out of range) naming it."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name}: expected an int >= {low}{what}, got {value!r}")
    if value < low or (high is not None and value > high):
        bound = f"in [{low}, {high}]" if high is not None else f">= {low}"
        raise ValueError(f"{name}: expected an int {bound}{what}, got {value!r}")
    return int(value)


def check_number(name: str, value, low: float = 0.0, strict: bool = True) -> float:
    """``value`` as a finite float ``> low`` (``>= low`` when not strict), or an error naming it."""
    sign = ">" if strict else ">="
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name}: expected a finite number {sign} {low}, got {value!r}") from None
    if not math.isfinite(x) or (x <= low if strict else x < low):
        raise ValueError(f"{name}: expected a finite number {sign} {low}, got {value!r}")
    return x


def check_bool(name: str, value) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name}: expected a bool, got {value!r}")
    return bool(value)


def vector_seeds(seed, num_envs: int) -> list:
    """Per sub-environment seeds, as `gymnasium.vector.SyncVectorEnv` gives them: an int s -> s, s+1, ...;
    a list is taken as is; None -> None for each."""
    if seed is None:
        return [None] * num_envs
    if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
        return [int(seed) + i for i in range(num_envs)]
    if isinstance(seed, (str, bytes)) or not hasattr(seed, "__len__"):
        raise TypeError(f"seed: expected an int, None or {num_envs} seeds, received {seed!r}")
    seeds = list(seed)
    if len(seeds) != num_envs:
        raise ValueError(f"seed: expected an int, None or {num_envs} seeds, received {len(seeds)}")
    for i, s in enumerate(seeds):
        if s is not None and (isinstance(s, bool) or not isinstance(s, (int, np.integer)) or s < 0):
            raise TypeError(f"seed[{i}]: expected a non-negative int or None, received {s!r}")
    return seeds


def vector_reset_seed(seed):
    """The seed to hand to `gymnasium.vector.VectorEnv.reset` (which takes an int only)."""
    return seed if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool) else None


def new_rng(seed) -> np.random.Generator:
    """The generator `gymnasium.Env.reset(seed=seed)` would make."""
    return seeding.np_random(seed)[0]


@dataclass(frozen=True)
class Timing:
    """Seconds a solver took in a step, as reported in ``info``.

    Wall time is a measurement, not part of the transition: the field is left out of equality
    (``field(compare=False)``), so two steps that did the same thing compare equal (what
    `gymnasium.utils.env_checker.check_env`'s determinism checks and the envs' tests rely on).
    ``float(timing)`` gives the seconds.
    """

    seconds: float = field(compare=False)

    def __float__(self) -> float:
        return float(self.seconds)


def reset_mask(options, num_envs: int) -> np.ndarray:
    """The sub-environments a vector ``reset`` resets: ``options["reset_mask"]`` (a bool array of shape
    ``(num_envs,)``, Gymnasium's partial-reset convention) or all of them."""
    if not options or "reset_mask" not in options:
        return np.ones(num_envs, dtype=bool)
    mask = options["reset_mask"]
    if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_ or mask.shape != (num_envs,):
        raise ValueError(f"options['reset_mask']: expected a bool numpy array of shape ({num_envs},), received "
                         f"{type(mask).__name__} {getattr(mask, 'dtype', '')} {getattr(mask, 'shape', '')}")
    return mask
