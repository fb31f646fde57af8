"""The navigation MDP of the authors' StreetLearn engine (paper Sec. V; docs/reference.md, City navigation).

- Actions, ``Discrete(5)``: 0 moves to the neighbour within ``forward_cone`` (30) degrees of
  the heading (the nearest in angle; none: stay), 1 / 2 turn +10 / -10 degrees, 3 / 4 turn
  +20 / -20 degrees.
- Reset: the start is uniform among the nodes within ``start_radius`` (r = 5) graph hops of
  the city's source, the heading uniform on the 10-degree grid.
- Reward: ``milestones`` (L = 15) reward points from start to goal. L - 1 milestones lie at
  distances ``d0 * k / L`` (k = L-1, ..., 1) from the goal, ``d0`` the start's distance; a
  step pays 1 for each milestone its new distance drops below, but only for a forward move
  to a node not visited in this episode whose distance is the episode's best so far. The
  L-th point is the goal itself: coming within ``goal_radius`` metres pays 1 and ends the
  episode (terminated). A return of L is a finished route.
- ``max_steps`` (700) steps end an episode (truncated).
- Odometry: the agent's position relative to the episode's start, in units of
  ``odometry_scale`` metres.
- State (:meth:`StreetNav.state`, :data:`STATE_LAYOUT`): the agent's pose for a dataset's
  ``"state"`` key, not an observation of the MDP.
"""

from __future__ import annotations

import numpy as np

from .city import City
from .render import PanoramaSource

__all__ = ["ACTIONS", "STATE_LAYOUT", "STATE_SIZE", "StreetNav"]

#: action index -> heading change in degrees (None: move forward)
ACTIONS: tuple[float | None, ...] = (None, 10.0, -10.0, 20.0, -20.0)

#: the float32 pose of :meth:`StreetNav.state`: (name, size) in order. Positions are relative
#: to the goal, the one point every episode of a city (a dataset task) shares: the value is a
#: function of the way left to it, whereas a start-relative position means something else in
#: each episode (the odometry, kept as the agent observes it).
STATE_LAYOUT = (
    ("goal_offset", 2),  # agent - goal, metres (east, north)
    ("heading_cos_sin", 2),  # cos and sin of the compass heading: the facing direction's north and east parts
    ("odometry", 2),  # :meth:`StreetNav.odometry`: (east, north) from the start, in odometry_scale metres
    ("goal_distance", 1),  # straight-line metres to the goal, what the milestones measure
    ("next_milestone", 1),  # k of the next milestone radius d0 * k / L to cross (L - 1 down to 0: only the goal left)
)
STATE_SIZE = sum(n for _, n in STATE_LAYOUT)


class StreetNav:
    """One navigation episode at a time in ``city``, seen through ``views`` (the authors'
    StreetLearn MDP, paper Sec. V; see the module docstring).

    Args:
        city: the city (its ``source`` and ``goal`` define the task).
        views: the panoramas (:class:`FacadeRenderer`, or real StreetLearn imagery).
        start_radius: r, the start set's radius in graph hops around the source.
        milestones: L, reward points per route (the goal's included).
        max_steps: the horizon.
        goal_radius: metres from the goal that end an episode.
        forward_cone: degrees either side of the heading in which a forward move finds a
            neighbour.
        odometry_scale: metres per odometry unit.

    Examples:
        >>> import numpy as np
        >>> from vep_torchrl.envs.street_nav import STATE_SIZE, FacadeRenderer, StreetNav, make_city
        >>> city = make_city("WallStreet", blocks=(3, 3))  # a small test city
        >>> nav = StreetNav(city, FacadeRenderer(city), max_steps=10)
        >>> nav.reset(np.random.default_rng(0))
        >>> nav.node, nav.heading, len(nav.starts)
        (125, 220.0, 15)
        >>> nav.step(1), nav.heading  # turn +10 degrees: no reward, not done
        ((0.0, False, False), 230.0)
        >>> nav.pixels().shape, nav.state().shape == (STATE_SIZE,)
        ((3, 84, 84), True)

        A forward move from the source, facing its neighbour at bearing 301 degrees:

        >>> nav.reset(np.random.default_rng(0), start=city.source, heading=300.0)
        >>> ahead = nav.forward_neighbor()
        >>> nav.step(0), nav.node == ahead, nav.odometry().round(3)
        ((0.0, False, False), True, array([-0.082,  0.049], dtype=float32))
        >>> [nav.step(1) for _ in range(9)][-1]  # the 10th step truncates
        (0.0, False, True)
    """

    def __init__(
        self,
        city: City,
        views: PanoramaSource,
        *,
        start_radius: int = 5,
        milestones: int = 15,
        max_steps: int = 700,
        goal_radius: float = 1.0,
        forward_cone: float = 30.0,
        odometry_scale: float = 100.0,
    ):
        if start_radius < 0 or milestones < 1 or max_steps < 1 or goal_radius <= 0 or not 0 < forward_cone < 180 or odometry_scale <= 0:
            raise ValueError(
                "need start_radius >= 0, milestones >= 1, max_steps >= 1, goal_radius > 0, 0 < forward_cone < 180 "
                f"and odometry_scale > 0; got {start_radius}, {milestones}, {max_steps}, {goal_radius}, {forward_cone}, {odometry_scale}."
            )
        self.city, self.views = city, views
        self.start_radius, self.milestones, self.max_steps = int(start_radius), int(milestones), int(max_steps)
        self.goal_radius, self.forward_cone, self.odometry_scale = float(goal_radius), float(forward_cone), float(odometry_scale)
        self.goal_xy = city.xy[city.goal]
        self.distance = np.hypot(*(city.xy - self.goal_xy).T)  # every node's distance to the goal
        hops = city.hops_from(city.source)
        starts = np.flatnonzero((hops >= 0) & (hops <= self.start_radius) & (self.distance >= self.goal_radius))
        if not len(starts):
            raise ValueError(f"city {city.name!r}: no start node within {start_radius} hops of the source lies outside the goal radius.")
        if hops[city.goal] < 0:
            raise ValueError(f"city {city.name!r}: the goal cannot be reached from the source.")
        self.starts = starts
        self.node = self.start = int(starts[0])
        self.heading = 0.0
        self.steps = 0
        self.visited: set[int] = set()

    # -- the MDP ------------------------------------------------------------------------
    def reset(self, rng: np.random.Generator, *, start: int | None = None, heading: float | None = None) -> None:
        """A new episode from a random start (or ``start`` / ``heading`` when given)."""
        self.node = self.start = int(rng.choice(self.starts) if start is None else start)
        self.heading = float(10.0 * rng.integers(36) if heading is None else heading % 360.0)
        self.steps = 0
        self.visited = {self.node}
        self.d0 = float(self.distance[self.node])
        self.best = self.d0
        self.next_milestone = self.milestones - 1  # the k of the next radius d0 * k / L to cross

    def forward_neighbor(self) -> int | None:
        """The node a forward move reaches from here, if any."""
        nbrs = self.city.neighbors[self.node]
        if not len(nbrs):
            return None
        off = np.abs((self.city.neighbor_bearings(self.node) - self.heading + 180.0) % 360.0 - 180.0)
        k = int(np.argmin(off))
        return int(nbrs[k]) if off[k] <= self.forward_cone else None

    def step(self, action: int) -> tuple[float, bool, bool]:
        """Apply ``action``; returns ``(reward, terminated, truncated)``."""
        if not 0 <= action < len(ACTIONS):
            raise ValueError(f"navigation actions are 0..{len(ACTIONS) - 1}, got {action}.")
        reward, terminated = 0.0, False
        turn = ACTIONS[action]
        if turn is not None:
            self.heading = (self.heading + turn) % 360.0
        else:
            nxt = self.forward_neighbor()
            if nxt is not None:
                fresh = nxt not in self.visited
                self.node = nxt
                self.visited.add(nxt)
                d = float(self.distance[nxt])
                if fresh and d < self.best:
                    self.best = d
                    while self.next_milestone >= 1 and d < self.d0 * self.next_milestone / self.milestones:
                        reward += 1.0
                        self.next_milestone -= 1
                if d < self.goal_radius:
                    reward += 1.0
                    terminated = True
        self.steps += 1
        return reward, terminated, (not terminated) and self.steps >= self.max_steps

    # -- observations -------------------------------------------------------------------
    def pixels(self) -> np.ndarray:
        """uint8 ``[3, H, W]``: the view at the current node and heading."""
        return self.views.view(self.node, self.heading)

    def odometry(self) -> np.ndarray:
        """float32 ``[2]``: (east, north) from the episode's start, in ``odometry_scale`` m."""
        return ((self.city.xy[self.node] - self.city.xy[self.start]) / self.odometry_scale).astype(np.float32)

    def state(self) -> np.ndarray:
        """float32 ``[STATE_SIZE]``: the pose now, laid out as :data:`STATE_LAYOUT` (the
        dataset's ``"state"`` of the frame :meth:`pixels` shows now)."""
        h = np.radians(self.heading)
        offset = self.city.xy[self.node] - self.goal_xy
        pose = [offset, [np.cos(h), np.sin(h)], self.odometry(), [self.distance[self.node], self.next_milestone]]
        return np.concatenate(pose).astype(np.float32)
