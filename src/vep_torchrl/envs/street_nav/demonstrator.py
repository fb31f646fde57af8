"""Suboptimal navigation demonstrations: the authors' generator and the paper's quality dials.

The authors' demonstrations (docs/reference.md, City navigation) start within r hops of the source and
follow shortest paths forced through two random intermediate waypoints to the goal: they
reach the goal, but by a detour. :class:`RouteDemonstrator` plays such routes in a
:class:`StreetNav` with the MDP's own actions (turn towards the next node in 20- and
10-degree steps, then forward), so a demonstration earns the rewards the MDP pays.

The paper's data-quality study (Sec. V, Fig. 7) varies the data:

- ``length=(lo, hi)``: episode-length bands (< 400, 500-800, 1000-1400 steps). Waypoints
  are redrawn until the route fits below ``hi``; a route still shorter than ``lo`` is
  padded to a length drawn uniformly in the band by looking around (turning in place at
  random points of the route and back: it changes no reward);
- ``completion=0.1``: episodes cut after 10% of the route's steps;
- ``min_return``: keep only episodes whose return is at least this (the paper's bands hold
  returns of 12-15);
- several cities: one dataset task per city (``vep collect`` does that).
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator, Sequence

import numpy as np

from .task import StreetNav

__all__ = ["RouteDemonstrator", "route_actions"]


def route_actions(nav: StreetNav, path: Sequence[int], heading: float) -> list[int]:
    """The actions that walk ``path`` (consecutive neighbours) from ``heading``: turn
    towards the next node (+-20 while more than 15 degrees off, then +-10) and move."""
    city, actions = nav.city, []
    for u, v in itertools.pairwise(path):
        target = float(np.degrees(np.arctan2(*(city.xy[v] - city.xy[u]))) % 360.0)
        while True:
            off = (target - heading + 180.0) % 360.0 - 180.0
            if abs(off) <= 5.0 + 1e-9:
                break
            step = 20.0 if abs(off) > 15.0 else 10.0
            actions.append((3 if off > 0 else 4) if step == 20.0 else (1 if off > 0 else 2))
            heading = (heading + (step if off > 0 else -step)) % 360.0
        actions.append(0)
    return actions


class RouteDemonstrator:
    """Episodes of shortest paths through ``waypoints`` random nodes to the goal.

    Args:
        nav: the navigation env to play in (its ``max_steps`` is ignored: a demonstration
            is as long as its route).
        waypoints: intermediate nodes per route (the authors': 2), drawn uniformly among
            the city's nodes.
        length: ``(lo, hi)`` steps per episode, or ``None`` for any length.
        completion: the fraction of each route played (1: to the goal).
        min_return: episodes with a smaller return are redrawn.
        max_tries: routes drawn per episode before giving up with an error.
    """

    def __init__(
        self,
        nav: StreetNav,
        *,
        waypoints: int = 2,
        length: Sequence[int] | None = None,
        completion: float = 1.0,
        min_return: float = 0.0,
        max_tries: int = 200,
    ):
        if waypoints < 0 or not 0.0 < completion <= 1.0 or max_tries < 1:
            raise ValueError(f"need waypoints >= 0, 0 < completion <= 1 and max_tries >= 1; got {waypoints}, {completion}, {max_tries}.")
        if length is not None and (len(length) != 2 or not 1 <= length[0] <= length[1]):
            raise ValueError(f"length is a band [lo, hi] of steps with 1 <= lo <= hi, got {length!r}.")
        if min_return > nav.milestones:
            raise ValueError(f"min_return {min_return} exceeds the most an episode can earn ({nav.milestones} milestones).")
        self.nav, self.waypoints, self.completion, self.min_return, self.max_tries = nav, int(waypoints), float(completion), float(min_return), int(max_tries)
        self.length = None if length is None else (int(length[0]), int(length[1]))

    def _route(self, rng: np.random.Generator) -> list[int]:
        nav, city = self.nav, self.nav.city
        stops = [nav.node, *rng.integers(0, len(city), self.waypoints).tolist(), city.goal]
        path = [nav.node]
        for a, b in itertools.pairwise(stops):
            path += city.shortest_path(int(a), int(b))[1:]
        actions = route_actions(nav, path, nav.heading)
        if self.completion < 1.0:
            actions = actions[: max(1, round(self.completion * len(actions)))]
        return actions

    @staticmethod
    def _pad(actions: list[int], lo: int, rng: np.random.Generator) -> list[int]:
        """Insert looks around that end where they began until ``lo`` steps: full circles
        (36 turns of 10 degrees), then +10/-10 pairs and +20/-10/-10 triples."""
        while len(actions) < lo:
            need = lo - len(actions)
            if need >= 38 or need == 36:
                unit = [1 if rng.random() < 0.5 else 2] * 36
            elif need % 2 == 0 or need == 1:  # one step short: overshoot by one
                unit = [1, 2]
            else:
                unit = [3, 2, 2]
            at = int(rng.integers(0, len(actions) + 1))
            actions[at:at] = unit
        return actions

    def episodes(self, rng: np.random.Generator) -> Iterator[tuple[list[np.ndarray], list[float], bool, list[np.ndarray]]]:
        """Demonstrations, forever: ``(views [T] of uint8 [3, H, W], rewards [T], reached goal,
        poses [T] of float32 [STATE_SIZE])``, each pose taken with its view
        (:meth:`StreetNav.state`)."""
        nav = self.nav
        while True:
            for _ in range(self.max_tries):
                nav.reset(rng)
                actions = self._route(rng)
                if self.length is not None:
                    if len(actions) > self.length[1]:
                        continue
                    lo, hi = self.length
                    actions = self._pad(actions, int(rng.integers(max(lo, len(actions)), hi + 1)), rng)
                views, rewards, states, terminated = [], [], [], False
                for a in actions:
                    views.append(nav.pixels())
                    states.append(nav.state())
                    r, terminated, _ = nav.step(a)
                    rewards.append(r)
                    if terminated:
                        break
                fits = self.length is None or self.length[0] <= len(rewards) <= self.length[1]  # a route may cross the goal early
                if fits and sum(rewards) >= self.min_return:
                    yield views, rewards, terminated, states
                    break
            else:
                raise RuntimeError(
                    f"no demonstration in {nav.city.name} met length={self.length}, completion={self.completion}, "
                    f"min_return={self.min_return} in {self.max_tries} routes: widen the band or lower min_return."
                )
