"""Cities in the StreetLearn data model: a graph of panorama nodes (docs/reference.md, City navigation).

A :class:`City` is what StreetLearn's LevelDB holds, less the imagery: node ids, metric
positions (metres east / north of the city's origin), a heading per node, the neighbour
lists of ``panos_connectivity``, and a source and goal for the navigation task. Views come
from a :class:`PanoramaSource`: the facade ray-caster (:mod:`.render`) for the procedural
cities, the stored JPEG panoramas for real StreetLearn data (:mod:`.streetlearn`).

Headings are compass degrees: 0 is north (+y), 90 east (+x), increasing clockwise.

The procedural cities are street grids (:class:`CityStyle`: block size, rotation, dropped
streets, jitter, nodes every ~10 m like StreetLearn's panoramas) lined with box buildings
whose facades, windows, colours, sky and road give each city its own look.
"""

from __future__ import annotations

import dataclasses
import heapq
import itertools
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["CITY_STYLES", "DEFAULT_DISPLACEMENT", "Buildings", "City", "CityStyle", "bearing", "canonical_city", "generate_city", "make_city"]


def bearing(dx: np.ndarray | float, dy: np.ndarray | float) -> np.ndarray | float:
    """Compass bearing in degrees [0, 360) of the displacement (dx east, dy north).

    Args:
        dx: metres east (a number or an array).
        dy: metres north (the same shape as ``dx``, or broadcastable).

    Returns:
        The bearing, 0 north, 90 east, increasing clockwise (a numpy scalar or array).

    Examples:
        >>> import numpy as np
        >>> from vep_torchrl.envs.street_nav import bearing
        >>> float(bearing(1.0, 0.0)), float(bearing(1.0, 1.0))
        (90.0, 45.0)
        >>> bearing(np.array([0.0, 1.0, 0.0, -1.0]), np.array([1.0, 0.0, -1.0, 0.0]))
        array([  0.,  90., 180., 270.])
    """
    return np.degrees(np.arctan2(dx, dy)) % 360.0


@dataclass
class Buildings:
    """Box buildings: footprint wall segments and per-building looks.

    ``walls`` is ``[S, 4]`` (x0, y0, x1, y1) with ``wall_building[S]`` naming its building;
    per building: ``height`` (m), ``color`` (RGB 0-1), ``window`` ((spacing, floor) in m).

    Args:
        walls: ``[S, 4]`` float wall segments, metres (east, north); a footprint's walls wind
            counter-clockwise, so that their outward side is known.
        wall_building: ``[S]`` int64, the building of each wall.
        height: ``[B]`` each building's height in metres.
        color: ``[B, 3]`` each building's facade colour (RGB in 0-1).
        window: ``[B, 2]`` each building's window (spacing, floor height) in metres.

    Examples:
        >>> from vep_torchrl.envs.street_nav import make_city
        >>> buildings = make_city("CMU", blocks=(2, 2)).buildings  # a small test city
        >>> buildings.walls.shape, buildings.wall_building.shape
        ((64, 4), (64,))
        >>> buildings.height.shape, buildings.color.shape, buildings.window.shape
        ((16,), (16, 3), (16, 2))
        >>> int(buildings.wall_building.max()) + 1  # four walls per box
        16
    """

    walls: np.ndarray
    wall_building: np.ndarray
    height: np.ndarray
    color: np.ndarray
    window: np.ndarray


@dataclass
class City:
    """A navigation graph: the StreetLearn data model.

    Args:
        name: the city's name.
        ids: the node (panorama) ids.
        xy: ``[N, 2]`` metric positions (metres east, north).
        heading: ``[N]`` each panorama's heading (compass degrees).
        neighbors: per node, the indices of its neighbours (an undirected graph).
        source: the index of the task's source node.
        goal: the index of the goal node.
        buildings: the facades of a procedural city (``None`` for real data).
        style: the look of a procedural city (``None`` for real data).

    Examples:
        >>> import numpy as np
        >>> from vep_torchrl.envs.street_nav import City
        >>> xy = np.array([[0.0, 0.0], [0.0, 10.0], [10.0, 10.0]])  # north, then east
        >>> neighbors = [np.array([1]), np.array([0, 2]), np.array([1])]
        >>> city = City("corner", ["a", "b", "c"], xy, np.zeros(3), neighbors, source=0, goal=2)
        >>> len(city), city.neighbor_bearings(1), city.hops_from(0)
        (3, array([180.,  90.]), array([0, 1, 2]))
        >>> city.shortest_path(0, 2), city.nearest((9.0, 12.0))
        ([0, 1, 2], 2)
        >>> moved = city.with_task(2, (-10.0, -10.0))  # the goal nearest source + displacement
        >>> moved.source, moved.goal
        (2, 0)
    """

    name: str
    ids: list[str]
    xy: np.ndarray
    heading: np.ndarray
    neighbors: list[np.ndarray]
    source: int = 0
    goal: int = 0
    buildings: Buildings | None = None
    style: CityStyle | None = None

    def __post_init__(self) -> None:
        n = len(self.ids)
        if self.xy.shape != (n, 2) or self.heading.shape != (n,) or len(self.neighbors) != n:
            raise ValueError(f"city {self.name!r}: ids, xy [N, 2], heading [N] and neighbors must all have N={n} entries.")
        for i, nbrs in enumerate(self.neighbors):
            if len(nbrs) and (nbrs.min() < 0 or nbrs.max() >= n or (nbrs == i).any()):
                raise ValueError(f"city {self.name!r}: node {self.ids[i]!r} has a neighbour index outside 0..{n - 1} or itself.")
        self._bearings = [bearing(*(self.xy[nbrs] - self.xy[i]).T) for i, nbrs in enumerate(self.neighbors)]

    def __len__(self) -> int:
        return len(self.ids)

    def neighbor_bearings(self, node: int) -> np.ndarray:
        """The compass bearing from ``node`` to each of its neighbours."""
        return self._bearings[node]

    def hops_from(self, node: int) -> np.ndarray:
        """Graph hops from ``node`` to every node (-1: unreachable), by breadth-first search."""
        hops = np.full(len(self), -1, dtype=np.int64)
        hops[node] = 0
        queue = deque([node])
        while queue:
            u = queue.popleft()
            for v in self.neighbors[u]:
                if hops[v] < 0:
                    hops[v] = hops[u] + 1
                    queue.append(v)
        return hops

    def shortest_path(self, start: int, end: int) -> list[int]:
        """The nodes of a shortest path by metric length (Dijkstra), ``start`` to ``end``."""
        dist = {start: 0.0}
        prev: dict[int, int] = {}
        heap = [(0.0, start)]
        while heap:
            d, u = heapq.heappop(heap)
            if u == end:
                break
            if d > dist[u]:
                continue
            for v in self.neighbors[u]:
                nd = d + float(np.hypot(*(self.xy[v] - self.xy[u])))
                if nd < dist.get(int(v), math.inf):
                    dist[int(v)], prev[int(v)] = nd, u
                    heapq.heappush(heap, (nd, int(v)))
        if end not in dist:
            raise ValueError(f"city {self.name!r}: node {self.ids[end]!r} cannot be reached from {self.ids[start]!r}.")
        path = [end]
        while path[-1] != start:
            path.append(prev[path[-1]])
        return path[::-1]

    def nearest(self, point: Sequence[float]) -> int:
        """The node nearest to a metric point."""
        return int(np.argmin(np.hypot(*(self.xy - np.asarray(point, dtype=np.float64)).T)))

    def with_task(self, source: int, displacement: Sequence[float]) -> City:
        """This city with ``source`` and the goal at the node nearest ``source + displacement``."""
        goal = self.nearest(self.xy[source] + np.asarray(displacement, dtype=np.float64))
        return dataclasses.replace(self, source=int(source), goal=goal)


@dataclass(frozen=True)
class CityStyle:
    """How a procedural city looks and how its streets run.

    Streets: ``blocks`` (nx, ny) blocks of ``block`` metres, rotated by ``rotation``
    degrees, a fraction ``drop`` of the street segments between crossings removed (the
    graph stays connected), nodes every ~``spacing`` metres, jittered by ``jitter`` metres.
    Buildings: lots ``lot`` (min, max) metres wide, ``height`` (min, max) metres, set back
    ``setback`` metres from the street's centre line, coloured from ``facades`` with
    windows of ``window_color`` every ``window`` (spacing, floor height) metres.
    Scene: ``sky`` (zenith, horizon), ``road`` and ``sidewalk`` colours, ``fog`` distance
    in metres. Colours are RGB in 0-1.

    Args:
        blocks: (nx, ny) street blocks.
        block: a block's side in metres.
        rotation: compass degrees the grid is turned by (clockwise).
        drop: the fraction of street segments removed.
        spacing: metres between nodes along a street.
        jitter: the standard deviation of the nodes' positions, metres.
        lot: (min, max) building widths, metres.
        height: (min, max) building heights, metres.
        setback: metres from a street's centre line to the facades.
        facades: the facade colours buildings are drawn from.
        window_color: the windows' colour.
        window: (spacing, floor height) of the windows, metres.
        sky: (zenith, horizon) colours.
        road: the road's colour.
        sidewalk: the sidewalk's colour.
        fog: metres over which the scene fades into the horizon colour.

    Examples:
        >>> from vep_torchrl.envs.street_nav import CITY_STYLES, CityStyle, generate_city
        >>> style = CITY_STYLES["UnionSquare"]
        >>> style.blocks, style.drop, style.height
        ((6, 6), 0.08, (12.0, 22.0))
        >>> len(generate_city(CityStyle(blocks=(2, 2)), seed=0, displacement=(40.0, 60.0)))
        93
    """

    blocks: tuple[int, int] = (6, 6)
    block: float = 80.0
    rotation: float = 0.0
    drop: float = 0.0
    spacing: float = 10.0
    jitter: float = 0.5
    lot: tuple[float, float] = (12.0, 25.0)
    height: tuple[float, float] = (10.0, 40.0)
    setback: float = 9.0
    facades: tuple[tuple[float, float, float], ...] = ((0.6, 0.6, 0.6),)
    window_color: tuple[float, float, float] = (0.2, 0.25, 0.35)
    window: tuple[float, float] = (3.0, 3.5)
    sky: tuple[tuple[float, float, float], tuple[float, float, float]] = ((0.35, 0.55, 0.9), (0.75, 0.85, 0.95))
    road: tuple[float, float, float] = (0.3, 0.3, 0.32)
    sidewalk: tuple[float, float, float] = (0.6, 0.6, 0.58)
    fog: float = 250.0


#: the paper's six cities (docs/reference.md, City navigation), each with a look of its own: three in
#: Manhattan, three in Pittsburgh
CITY_STYLES: dict[str, CityStyle] = {
    "WallStreet": CityStyle(
        blocks=(6, 7), block=70.0, rotation=29.0, jitter=0.3, lot=(14.0, 28.0), height=(35.0, 90.0), setback=8.0,
        facades=((0.55, 0.53, 0.5), (0.68, 0.64, 0.58), (0.42, 0.42, 0.45), (0.75, 0.72, 0.66)),
        window_color=(0.15, 0.18, 0.24), window=(2.5, 3.2),
        sky=((0.55, 0.62, 0.72), (0.82, 0.84, 0.86)), road=(0.22, 0.22, 0.24), sidewalk=(0.55, 0.54, 0.52), fog=180.0,
    ),
    "UnionSquare": CityStyle(
        blocks=(6, 6), block=80.0, rotation=-16.0, drop=0.08, jitter=0.5, lot=(8.0, 14.0), height=(12.0, 22.0), setback=9.0,
        facades=((0.55, 0.27, 0.2), (0.62, 0.35, 0.25), (0.45, 0.22, 0.18), (0.7, 0.55, 0.42)),
        window_color=(0.9, 0.88, 0.8), window=(2.2, 3.3),
        sky=((0.2, 0.45, 0.85), (0.65, 0.8, 0.95)), road=(0.32, 0.3, 0.3), sidewalk=(0.7, 0.68, 0.62), fog=260.0,
    ),
    "HudsonRiver": CityStyle(
        blocks=(5, 7), block=90.0, rotation=61.0, jitter=0.4, lot=(20.0, 40.0), height=(40.0, 120.0), setback=11.0,
        facades=((0.25, 0.5, 0.55), (0.3, 0.6, 0.7), (0.2, 0.35, 0.45), (0.5, 0.7, 0.75)),
        window_color=(0.75, 0.9, 0.95), window=(1.8, 2.8),
        sky=((0.1, 0.35, 0.75), (0.55, 0.75, 0.95)), road=(0.25, 0.27, 0.3), sidewalk=(0.45, 0.5, 0.52), fog=320.0,
    ),
    "CMU": CityStyle(
        blocks=(6, 6), block=75.0, rotation=8.0, drop=0.15, jitter=1.0, lot=(18.0, 35.0), height=(8.0, 18.0), setback=10.0,
        facades=((0.62, 0.38, 0.28), (0.7, 0.6, 0.45), (0.55, 0.45, 0.35), (0.5, 0.3, 0.25)),
        window_color=(0.25, 0.3, 0.28), window=(3.5, 4.0),
        sky=((0.45, 0.6, 0.8), (0.85, 0.88, 0.9)), road=(0.35, 0.36, 0.34), sidewalk=(0.35, 0.5, 0.3), fog=220.0,
    ),
    "Allegheny": CityStyle(
        blocks=(7, 6), block=65.0, rotation=-38.0, drop=0.2, jitter=0.8, lot=(7.0, 12.0), height=(6.0, 12.0), setback=8.5,
        facades=((0.85, 0.75, 0.45), (0.75, 0.8, 0.7), (0.9, 0.85, 0.75), (0.6, 0.7, 0.85), (0.8, 0.55, 0.5)),
        window_color=(0.3, 0.25, 0.2), window=(2.8, 3.0),
        sky=((0.3, 0.5, 0.75), (0.8, 0.85, 0.9)), road=(0.4, 0.38, 0.35), sidewalk=(0.4, 0.55, 0.35), fog=200.0,
    ),
    "SouthShore": CityStyle(
        blocks=(5, 6), block=100.0, rotation=22.0, drop=0.1, jitter=0.6, lot=(30.0, 55.0), height=(8.0, 20.0), setback=12.0,
        facades=((0.45, 0.4, 0.38), (0.5, 0.3, 0.2), (0.35, 0.35, 0.4), (0.6, 0.5, 0.4)),
        window_color=(0.15, 0.12, 0.1), window=(6.0, 5.0),
        sky=((0.6, 0.35, 0.45), (0.98, 0.65, 0.35)), road=(0.28, 0.26, 0.25), sidewalk=(0.5, 0.45, 0.4), fog=240.0,
    ),
}


def _street_grid(style: CityStyle, rng: np.random.Generator) -> tuple[np.ndarray, list[set[int]]]:
    """Nodes and undirected edges of the (unrotated) street grid, with dropped segments."""
    nx, ny = style.blocks
    per = max(1, round(style.block / style.spacing))  # nodes per block side
    index: dict[tuple[int, int], int] = {}
    points: list[tuple[float, float]] = []
    edges: list[set[int]] = []

    def node(key: tuple[int, int]) -> int:
        if key not in index:
            index[key] = len(points)
            points.append((key[0] * style.block / per, key[1] * style.block / per))
            edges.append(set())
        return index[key]

    # a street segment runs between two neighbouring crossings; each is (direction, i, j)
    segments = [("x", i, j) for i in range(nx) for j in range(ny + 1)] + [("y", i, j) for i in range(nx + 1) for j in range(ny)]
    rng.shuffle(segments)
    degree = {(i, j): (i > 0) + (i < nx) + (j > 0) + (j < ny) for i in range(nx + 1) for j in range(ny + 1)}
    keep = []
    for seg in segments:
        d, i, j = seg
        a, b = ((i, j), (i + 1, j)) if d == "x" else ((i, j), (i, j + 1))
        # dropping never strands a crossing: both ends keep at least two streets
        if rng.random() < style.drop and degree[a] > 2 and degree[b] > 2:
            degree[a] -= 1
            degree[b] -= 1
            continue
        keep.append(seg)
    for d, i, j in sorted(keep):
        keys = [(i * per + k, j * per) if d == "x" else (i * per, j * per + k) for k in range(per + 1)]
        ids = [node(k) for k in keys]
        for u, v in itertools.pairwise(ids):
            edges[u].add(v)
            edges[v].add(u)
    return np.asarray(points, dtype=np.float64), edges


def _largest_component(edges: list[set[int]]) -> np.ndarray:
    seen = np.full(len(edges), -1)
    best, best_size = 0, 0
    for start in range(len(edges)):
        if seen[start] >= 0:
            continue
        stack, size = [start], 0
        seen[start] = start
        while stack:
            u = stack.pop()
            size += 1
            for v in edges[u]:
                if seen[v] < 0:
                    seen[v] = start
                    stack.append(v)
        if size > best_size:
            best, best_size = start, size
    return np.flatnonzero(seen == best)


def _buildings(style: CityStyle, rng: np.random.Generator) -> Buildings:
    """Lots along the perimeter of every block (inner lots are never seen)."""
    nx, ny = style.blocks
    walls, owner, height, color, window = [], [], [], [], []

    def cuts(lo: float, hi: float) -> list[float]:
        out = [lo]
        while hi - out[-1] > style.lot[1]:
            out.append(out[-1] + rng.uniform(*style.lot))
        return [*out, hi]

    for i in range(nx):
        for j in range(ny):
            x0, x1 = i * style.block + style.setback, (i + 1) * style.block - style.setback
            y0, y1 = j * style.block + style.setback, (j + 1) * style.block - style.setback
            xs, ys = cuts(x0, x1), cuts(y0, y1)
            for a in range(len(xs) - 1):
                for b in range(len(ys) - 1):
                    if 0 < a < len(xs) - 2 and 0 < b < len(ys) - 2:
                        continue
                    bx0, bx1, by0, by1 = xs[a], xs[a + 1], ys[b], ys[b + 1]
                    k = len(height)
                    walls += [(bx0, by0, bx1, by0), (bx1, by0, bx1, by1), (bx1, by1, bx0, by1), (bx0, by1, bx0, by0)]
                    owner += [k] * 4
                    height.append(rng.uniform(*style.height))
                    base = np.asarray(style.facades[rng.integers(len(style.facades))])
                    color.append(np.clip(base * rng.uniform(0.85, 1.15), 0.0, 1.0))
                    window.append((style.window[0] * rng.uniform(0.85, 1.2), style.window[1]))
    return Buildings(
        walls=np.asarray(walls, dtype=np.float64),
        wall_building=np.asarray(owner, dtype=np.int64),
        height=np.asarray(height, dtype=np.float64),
        color=np.asarray(color, dtype=np.float64),
        window=np.asarray(window, dtype=np.float64),
    )


def _rotate(xy: np.ndarray, degrees: float) -> np.ndarray:
    """Rotate points clockwise (compass sense) by ``degrees`` about the origin."""
    t = math.radians(degrees)
    c, s = math.cos(t), math.sin(t)
    return np.stack([xy[..., 0] * c + xy[..., 1] * s, -xy[..., 0] * s + xy[..., 1] * c], axis=-1)


#: the navigation task's displacement from source to goal, the same in every city
DEFAULT_DISPLACEMENT = (150.0, 200.0)


def generate_city(style: CityStyle, seed: int, *, name: str = "city", displacement: Sequence[float] = DEFAULT_DISPLACEMENT) -> City:
    """A procedural city of ``style`` from ``seed``, with the task's source and goal.

    The source is picked so that ``source + displacement`` lands on a street node (within a
    few metres), near the middle of the city; the goal is that node.

    Args:
        style: the city's streets and look.
        seed: seeds the layout (streets dropped, jitter, buildings): the same seed, the same city.
        name: the city's name (its node ids are ``"<name>-00000"``, ...).
        displacement: metres (east, north) from the source to the goal.

    Returns:
        A :class:`City` with ``buildings`` and ``style``, its ``source`` and ``goal`` set.

    Examples:
        >>> import numpy as np
        >>> from vep_torchrl.envs.street_nav import CityStyle, generate_city
        >>> city = generate_city(CityStyle(blocks=(2, 2)), seed=0, name="tiny", displacement=(40.0, 60.0))
        >>> len(city), city.ids[0], city.source, city.goal
        (93, 'tiny-00000', 13, 77)
        >>> (city.xy[city.goal] - city.xy[city.source]).round(1)
        array([38.4, 59.9])
    """
    rng = np.random.default_rng(seed)
    points, edges = _street_grid(style, rng)
    keep = _largest_component(edges)
    remap = np.full(len(points), -1)
    remap[keep] = np.arange(len(keep))
    points = points[keep] + rng.normal(0.0, style.jitter, size=(len(keep), 2))
    neighbors = [np.asarray(sorted(remap[v] for v in edges[u]), dtype=np.int64) for u in keep]
    buildings = _buildings(style, rng)
    xy = _rotate(points, style.rotation)
    buildings.walls = _rotate(buildings.walls.reshape(-1, 2, 2), style.rotation).reshape(-1, 4)
    # a node's heading: along its first street
    heading = np.asarray([bearing(*(xy[nb[0]] - xy[u])) % 180.0 if len(nb) else 0.0 for u, nb in enumerate(neighbors)])
    city = City(name, [f"{name}-{i:05d}" for i in range(len(xy))], xy, heading, neighbors, buildings=buildings, style=style)
    return city.with_task(_pick_source(city, np.asarray(displacement, dtype=np.float64)), displacement)


def _pick_source(city: City, displacement: np.ndarray) -> int:
    centre = city.xy.mean(0)
    order = np.argsort(np.hypot(*(city.xy - (centre - displacement / 2)).T))
    best, best_err = int(order[0]), math.inf
    for cand in order[:200]:
        target = city.xy[cand] + displacement
        err = float(np.hypot(*(city.xy[city.nearest(target)] - target)))
        if err < best_err - 1e-9:
            best, best_err = int(cand), err
        if err < 3.0:
            break
    return best


#: the seeds of the six named cities (fixed: a city is the same wherever it is built)
_CITY_SEEDS = {name: 1000 + k for k, name in enumerate(CITY_STYLES)}


def make_city(name: str, *, seed: int | None = None, displacement: Sequence[float] = DEFAULT_DISPLACEMENT, **style_overrides) -> City:
    """One of :data:`CITY_STYLES` by name (``"WallStreet"``, ``"wall_street"``, ...).

    ``seed`` gives another street layout of the same look; ``style_overrides`` change the
    style's fields (e.g. ``blocks=(3, 3)`` for a small test city).

    Args:
        name: a city of :data:`CITY_STYLES` (case, ``_``, ``-`` and spaces ignored).
        seed: the layout's seed (default: the city's own, fixed, so that a city is the same
            wherever it is built).
        displacement: metres (east, north) from the source to the goal.
        **style_overrides: :class:`CityStyle` fields to change.

    Returns:
        The :class:`City`, named by its :data:`CITY_STYLES` key.

    Examples:
        >>> import numpy as np
        >>> from vep_torchrl.envs.street_nav import make_city
        >>> city = make_city("WallStreet")
        >>> len(city), city.name, city.source, city.goal
        (638, 'WallStreet', 81, 461)
        >>> np.array_equal(make_city("wall_street").xy, city.xy)  # the same city every time
        True
        >>> (city.xy[city.goal] - city.xy[city.source]).round(1)  # the default (150, 200) m
        array([147.8, 203.1])
        >>> len(make_city("WallStreet", blocks=(3, 3)))
        160
    """
    key = canonical_city(name)
    style = dataclasses.replace(CITY_STYLES[key], **style_overrides) if style_overrides else CITY_STYLES[key]
    return generate_city(style, _CITY_SEEDS[key] if seed is None else seed, name=key, displacement=displacement)


def canonical_city(name: str) -> str:
    """The :data:`CITY_STYLES` key for ``name``, with a clear error for unknown cities.

    Args:
        name: a city's name; case, ``_``, ``-`` and spaces are ignored.

    Returns:
        The key, e.g. ``"WallStreet"``; an unknown name is a ``ValueError`` that lists the cities.

    Examples:
        >>> from vep_torchrl.envs.street_nav import canonical_city
        >>> canonical_city("wall_street"), canonical_city("Union Square"), canonical_city("cmu")
        ('WallStreet', 'UnionSquare', 'CMU')
        >>> canonical_city("Paris")
        Traceback (most recent call last):
        ...
        ValueError: unknown city 'Paris'; the cities are WallStreet, UnionSquare, ...
    """
    key = name.replace("_", "").replace("-", "").replace(" ", "").lower()
    for city in CITY_STYLES:
        if city.lower() == key:
            return city
    raise ValueError(f"unknown city {name!r}; the cities are {', '.join(CITY_STYLES)} (or build a CityStyle with generate_city).")

