"""How often an ant-maze demonstrator reaches the goal: the trot or the trained follower,
over random start and goal cells (the tuning and checkpoint studies measure with it)."""

from __future__ import annotations

import numpy as np

from .ant_demonstrator import PathSteering, TrotDemonstrator, TrotParams
from .ant_goto import FollowerDemonstrator
from .ant_maze import AntMaze

__all__ = ["success_rate"]


def success_rate(maze: str, episodes: int, *, seed: int = 0, detour: float = 0.0, noise: float = 0.0,
                 max_steps: int = 1200, params: TrotParams | None = None, follower=None) -> dict:
    """Run the trot demonstrator (or, given a :class:`~vep_torchrl.collect.ant.GoToPolicy` as
    ``follower``, the :class:`~vep_torchrl.envs.ant_goto.FollowerDemonstrator`) for ``episodes``
    episodes of ``maze`` with random start and goal cells (``start_goal="random"``, no
    rendering). Returns ``{"success": fraction reached, "mean_steps": mean length of the
    successful episodes (nan if none), "episodes": n, "facing": the share of moving steps
    (torso faster than 0.2 m/s) that travel within 45 degrees of the heading, i.e. where the
    egocentric camera looks}``."""
    if int(episodes) < 1:
        raise ValueError(f"episodes must be >= 1; got {episodes}.")
    env = AntMaze(maze, render=False, start_goal="random", seed=seed, max_steps=max_steps)
    place_rng, rng = np.random.default_rng([seed, 0]), np.random.default_rng([seed, 1])
    if follower is None:
        demo: PathSteering = TrotDemonstrator(env, rng, detour=detour, noise=noise, params=params)
    else:
        demo = FollowerDemonstrator(env, follower, rng, detour=detour, noise=noise)
    lengths, facing = [], []
    for _ in range(int(episodes)):
        env.reset(place_rng)
        demo.begin()
        before = env.position()
        while True:
            _, terminated, truncated = env.step(demo.act())
            moved, before = env.position() - before, env.position()
            if np.hypot(*moved) > 0.2 * demo.agent_dt:
                facing.append(np.cos(np.arctan2(moved[1], moved[0]) - env.heading()) > np.cos(np.pi / 4))
            if terminated or truncated:
                break
        if env.goal_reached:
            lengths.append(env.steps)
    env.close()
    return {"success": len(lengths) / int(episodes), "mean_steps": float(np.mean(lengths)) if lengths else float("nan"),
            "episodes": int(episodes), "facing": float(np.mean(facing)) if facing else float("nan")}
