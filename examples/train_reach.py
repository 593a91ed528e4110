"""Train a Stable-Baselines3 agent on PandaReach-v0 and plot its learning curve against a random policy.

What it shows: an RL agent acting through the planner. The agent picks joint-space targets; each
step of the natively batched vector env plans all sub-environments in one `torchtraj.Planner`
call (warm-started from their previous plans) and executes the first segments. SB3 talks to
the Gymnasium vector env through the small `SB3VecEnv` adapter below (SB3 has its own VecEnv
API; the env's partial reset, ``options={"reset_mask": ...}``, gives SB3 its same-step resets).

Run (about 10 minutes on 2 busy cores):

    python examples/train_reach.py                  # SAC, 8000 transitions, 8 sub-environments

Output: ``examples/results/train_reach.png`` (training episode returns against the timestep,
with the random policy's mean and spread, a scripted policy that aims straight at the goal, and
the trained policy's deterministic evaluation)
and ``examples/results/train_reach.json`` (all returns). Needs ``pip install stable-baselines3``.
"""
from __future__ import annotations

import argparse
import json
import os
import time

import gymnasium
import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))


def _sb3_vec_env_class():
    from stable_baselines3.common.vec_env import VecEnv

    class SB3VecEnv(VecEnv):
        """A Gymnasium `VectorEnv` (with partial resets) seen as an SB3 `VecEnv`; records episode returns."""

        def __init__(self, venv):
            self.venv, self.steps = venv, 0
            super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)
            self.episodes: list[tuple[int, float]] = []  # (timestep at the episode's end, return)
            self._ret = np.zeros(venv.num_envs)
            self._actions = None

        def reset(self):
            seed = self._seeds[0] if self._seeds and self._seeds[0] is not None else None
            obs, _ = self.venv.reset(seed=seed)
            self._reset_seeds()
            self._ret[:] = 0
            return obs

        def step_async(self, actions):
            self._actions = actions

        def step_wait(self):
            a = np.clip(self._actions, self.action_space.low, self.action_space.high).astype(np.float32)
            obs, reward, term, trunc, _ = self.venv.step(a)
            done = term | trunc
            self.steps += self.num_envs
            self._ret += reward
            infos = [{} for _ in range(self.num_envs)]
            if done.any():
                for i in np.flatnonzero(done):
                    infos[i] = {"terminal_observation": obs[i].copy(),
                                "TimeLimit.truncated": bool(trunc[i] and not term[i])}
                    self.episodes.append((self.steps, float(self._ret[i])))
                    self._ret[i] = 0
                fresh, _ = self.venv.reset(options={"reset_mask": done})
                obs = obs.copy()
                obs[done] = fresh[done]
            return obs, reward.astype(np.float32), done, infos

        def close(self):
            self.venv.close()

        def get_attr(self, attr_name, indices=None):
            return [getattr(self.venv, attr_name)] * len(list(self._get_indices(indices)))

        def set_attr(self, attr_name, value, indices=None):
            setattr(self.venv, attr_name, value)

        def env_method(self, method_name, *args, indices=None, **kwargs):
            return [getattr(self.venv, method_name)(*args, **kwargs)]

        def env_is_wrapped(self, wrapper_class, indices=None):
            return [False] * len(list(self._get_indices(indices)))

    return SB3VecEnv


def run_policy(env, policy, episodes: int) -> list[float]:
    """Returns of the first ``episodes`` episodes finished by ``policy(obs) -> actions`` on the SB3 vec env."""
    start = len(env.episodes)
    obs = env.reset()
    while len(env.episodes) - start < episodes:
        obs, *_ = env.step(policy(obs))
    return [r for _, r in env.episodes[start: start + episodes]]


def main(argv=None, shared=None):
    """Train and plot; returns {"random": returns, "agent": returns} (``shared``: robot/problems to reuse)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--algo", choices=["sac", "ppo"], default="sac")
    ap.add_argument("--timesteps", type=int, default=8000, help="transitions (all sub-environments)")
    ap.add_argument("--num-envs", type=int, default=8)
    ap.add_argument("--families", nargs="+", default=["bookshelf_small"])
    ap.add_argument("--problems", type=int, default=16, help="problems of the families used (first ones)")
    ap.add_argument("--episode-steps", type=int, default=25)
    ap.add_argument("--eval-episodes", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=os.path.join(HERE, "results"))
    args = ap.parse_args(argv)
    from stable_baselines3 import PPO, SAC

    import envs  # noqa: F401  (registers the ids; "envs:torchtraj/..." would too)
    from torchtraj.data.mbm import load_mbm_problems
    from torchtraj.kinematics.robots import panda

    torch.manual_seed(args.seed)
    shared = dict(shared or {})
    robot = shared.get("robot") or panda().to(torch.float64)
    problems = shared.get("problems") or load_mbm_problems(args.families, joint_names=robot.joint_names,
                                                           dtype=torch.float64)
    problems = problems[: args.problems]
    venv = gymnasium.make_vec("torchtraj/PandaReach-v0", num_envs=args.num_envs, max_episode_steps=args.episode_steps,
                              robot=robot, problems=problems)
    env = _sb3_vec_env_class()(venv)
    env.seed(args.seed)
    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    random_returns = run_policy(env, lambda o: rng.uniform(-1, 1, (args.num_envs, 7)).astype(np.float32),
                                args.eval_episodes)
    t_random = time.perf_counter() - t0
    # a scripted reference: aim at the goal (obs[14:21] is goal - q, max_delta = 1 rad)
    seek_returns = run_policy(env, lambda o: np.clip(o[:, 14:21], -1, 1).astype(np.float32), args.eval_episodes)

    env.episodes.clear()
    env.steps = 0
    if args.algo == "sac":
        model = SAC("MlpPolicy", env, learning_starts=min(400, args.timesteps // 4), batch_size=128,
                    gradient_steps=4, train_freq=1, seed=args.seed, device="cpu")
    else:
        model = PPO("MlpPolicy", env, n_steps=max(8, 256 // args.num_envs), batch_size=64, seed=args.seed,
                    device="cpu")
    t0 = time.perf_counter()
    model.learn(total_timesteps=args.timesteps)
    t_train = time.perf_counter() - t0
    train_curve = list(env.episodes)
    agent_returns = run_policy(env, lambda o: model.predict(o, deterministic=True)[0], args.eval_episodes)

    os.makedirs(args.out, exist_ok=True)
    result = {"algo": args.algo, "timesteps": args.timesteps, "num_envs": args.num_envs, "families": args.families,
              "problems": len(problems), "episode_steps": args.episode_steps, "seed": args.seed,
              "train_seconds": t_train, "random_seconds": t_random, "random_returns": random_returns,
              "scripted_seek_returns": seek_returns, "agent_eval_returns": agent_returns, "train_episodes": train_curve}
    with open(os.path.join(args.out, "train_reach.json"), "w") as f:
        json.dump(result, f, indent=1)
    _plot(result, os.path.join(args.out, "train_reach.png"))
    return {"random": random_returns, "agent": agent_returns}


def _plot(result, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    ep = np.array(result["train_episodes"], dtype=float).reshape(-1, 2)
    if len(ep):
        ax.plot(ep[:, 0], ep[:, 1], ".", color="tab:blue", alpha=0.3, label="training episodes")
        k = max(1, min(16, len(ep) // 4))
        ax.plot(ep[k - 1:, 0], np.convolve(ep[:, 1], np.ones(k) / k, "valid"), color="tab:blue",
                label=f"training (moving mean of {k})")
    rnd = np.array(result["random_returns"])
    ax.axhline(rnd.mean(), color="tab:red", label=f"random policy ({len(rnd)} ep.)")
    ax.axhspan(rnd.mean() - rnd.std(), rnd.mean() + rnd.std(), color="tab:red", alpha=0.15)
    seek = np.array(result["scripted_seek_returns"])
    ax.axhline(seek.mean(), color="0.4", ls="--", label=f"scripted: aim at the goal ({len(seek)} ep.)")
    agent = np.array(result["agent_eval_returns"])
    ax.errorbar([result["timesteps"]], [agent.mean()], [agent.std()], fmt="s", color="tab:green",
                label=f"trained, deterministic ({len(agent)} ep.)")
    ax.set_xlabel("environment transitions")
    ax.set_ylabel("episode return")
    ax.set_title(f"PandaReach-v0, {result['algo'].upper()}, {result['num_envs']} batched sub-envs, "
                 f"{result['train_seconds'] / 60:.1f} min", fontsize=9)
    ax.legend(fontsize=7, loc="center left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
