"""Maze geometry: DMC-VB's seven 7x7 layouts, the cell <-> world mapping of the arena, wall
clearance, an episode's :class:`Placement`, and the shortest-path distance to a goal
(:func:`grid_geodesic`, :class:`GeodesicMap`) whose per-step decrease is the ant's reward.

numpy only: the layers above (:mod:`.scene`, :mod:`.sim`, :mod:`.env`) build on it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "MAZES", "XY_SCALE", "GeodesicMap", "Placement", "cell_to_world", "free_cells", "grid_geodesic", "maze_name",
    "maze_walls", "wall_clearance", "world_to_cell",
]

# DMC-VB's layouts ('*' wall, ' ' floor), rows top (+y) to bottom.
MAZES: dict[str, str] = {
    "empty7x7": "*******\n*     *\n*     *\n*     *\n*     *\n*     *\n*******",
    "easy7x7a": "*******\n** *  *\n*  *  *\n*  *  *\n*     *\n*    **\n*******",
    "easy7x7b": "*******\n*     *\n*  *  *\n* **  *\n*  ** *\n*     *\n*******",
    "easy7x7c": "*******\n*     *\n* *   *\n* *   *\n* *** *\n*     *\n*******",
    "medium7x7a": "*******\n*  *  *\n*    **\n*  *  *\n* * * *\n*     *\n*******",
    "medium7x7b": "*******\n*     *\n*** * *\n*     *\n*  ** *\n*     *\n*******",
    "medium7x7c": "*******\n*  *  *\n** *  *\n*     *\n* **  *\n*    **\n*******",
}
XY_SCALE = 2.5  # metres per maze cell (DMC-VB: an ant centred next to the target cannot touch it)


def maze_name(maze: str) -> str:
    """A checked maze name: ``maze`` itself if it is one of :data:`MAZES`, else a ``ValueError``
    that lists the seven names.

    Args:
        maze: the layout's name, e.g. ``"medium7x7a"``.

    Returns:
        ``maze``, unchanged.

    Examples:
        >>> from vep_torchrl.envs.ant_maze import maze_name
        >>> maze_name("medium7x7a")
        'medium7x7a'
        >>> maze_name("hard11x11a")
        Traceback (most recent call last):
        ...
        ValueError: unknown maze 'hard11x11a'; the ant mazes are empty7x7, easy7x7a, ...
    """
    if maze not in MAZES:
        raise ValueError(f"unknown maze {maze!r}; the ant mazes are {', '.join(MAZES)} (DMC-VB's 7x7 layouts).")
    return maze


def maze_walls(maze: str) -> np.ndarray:
    """``bool [rows, cols]``: True where the layout has a wall (row 0 is the top, +y, edge).

    Args:
        maze: one of :data:`MAZES`.

    Returns:
        a bool numpy array of the layout's shape (``[7, 7]`` for DMC-VB's mazes).

    Examples:
        >>> from vep_torchrl.envs.ant_maze import maze_walls
        >>> walls = maze_walls("easy7x7a")
        >>> walls.shape, walls.dtype, int(walls.sum())
        ((7, 7), dtype('bool'), 29)
        >>> walls[1].astype(int).tolist()  # the second row, "** *  *"
        [1, 1, 0, 1, 0, 0, 1]
    """
    return np.array([[c == "*" for c in row] for row in MAZES[maze_name(maze)].split("\n")], dtype=bool)


def free_cells(maze: str) -> list[tuple[int, int]]:
    """The floor cells ``(row, col)`` of a layout, row-major.

    Args:
        maze: one of :data:`MAZES`.

    Returns:
        a list of ``(row, col)`` int pairs, the cells where :func:`maze_walls` is False.

    Examples:
        >>> from vep_torchrl.envs.ant_maze import free_cells
        >>> cells = free_cells("empty7x7")
        >>> len(cells), cells[:2]
        (25, [(1, 1), (1, 2)])
        >>> len(free_cells("easy7x7a"))
        20
    """
    return [(int(r), int(c)) for r, c in np.argwhere(~maze_walls(maze))]


def cell_to_world(cells, shape: tuple[int, int], xy_scale: float = XY_SCALE) -> np.ndarray:
    """Cell centres ``(row, col)`` -> world ``[n, 2]`` xy, the mapping of
    ``MazeWithTargets.grid_to_world_positions`` (maze centred on the origin, rows going -y).

    Args:
        cells: ``(row, col)`` pairs (anything numpy reshapes to ``[n, 2]``).
        shape: the layout's ``(rows, cols)``.
        xy_scale: metres per cell (:data:`XY_SCALE`, 2.5).

    Returns:
        float64 ``[n, 2]``: the cells' centres in world xy (metres).

    Examples:
        >>> from vep_torchrl.envs.ant_maze import cell_to_world
        >>> cell_to_world([(1, 1), (5, 2)], (7, 7)).tolist()
        [[-5.0, 5.0], [-2.5, -5.0]]
    """
    rc = np.asarray(cells, dtype=np.float64).reshape(-1, 2)
    height, width = shape
    return np.stack([(rc[:, 1] - (width - 1) / 2) * xy_scale, -(rc[:, 0] - (height - 1) / 2) * xy_scale], -1)


def world_to_cell(xy, shape: tuple[int, int], xy_scale: float = XY_SCALE) -> np.ndarray:
    """World xy ``[n, 2]`` -> the ``(row, col)`` int cells that contain them (the inverse of
    :func:`cell_to_world`).

    Args:
        xy: world points (anything numpy reshapes to ``[n, 2]``), metres.
        shape: the layout's ``(rows, cols)``.
        xy_scale: metres per cell (:data:`XY_SCALE`, 2.5).

    Returns:
        int64 ``[n, 2]``: each point's ``(row, col)``.

    Examples:
        >>> from vep_torchrl.envs.ant_maze import cell_to_world, free_cells, world_to_cell
        >>> world_to_cell([[0.0, 0.0], [-5.0, 5.0], [-2.4, -5.1]], (7, 7)).tolist()
        [[3, 3], [1, 1], [5, 2]]
        >>> cells = free_cells("medium7x7a")
        >>> world_to_cell(cell_to_world(cells, (7, 7)), (7, 7)).tolist() == [list(c) for c in cells]
        True
    """
    p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    height, width = shape
    rc = np.stack([(height - 1) / 2 - p[:, 1] / xy_scale, (width - 1) / 2 + p[:, 0] / xy_scale], -1)
    return np.floor(rc + 0.5).astype(np.int64)


def wall_clearance(points, walls: np.ndarray, xy_scale: float = XY_SCALE) -> np.ndarray:
    """float64 ``[n]``: each world xy point's distance (metres) to the nearest wall cell of
    ``walls`` (0 inside a wall).

    Args:
        points: world xy points (anything numpy reshapes to ``[n, 2]``), metres.
        walls: bool ``[rows, cols]``, as :func:`maze_walls` gives.
        xy_scale: metres per cell (:data:`XY_SCALE`, 2.5).

    Returns:
        float64 ``[n]``: the distances, metres.

    Examples:
        >>> from vep_torchrl.envs.ant_maze import maze_walls, wall_clearance
        >>> # the empty maze's floor spans |x|, |y| < 6.25 m
        >>> wall_clearance([[0.0, 0.0], [0.0, 6.0], [-5.0, 5.0], [0.0, 7.0]], maze_walls("empty7x7")).tolist()
        [6.25, 0.25, 1.25, 0.0]
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    centres = cell_to_world(np.argwhere(walls), walls.shape, xy_scale)
    gap = np.maximum(np.abs(pts[:, None, :] - centres[None]) - xy_scale / 2, 0.0)
    return np.hypot(gap[..., 0], gap[..., 1]).min(1)


@dataclass(frozen=True)
class Placement:
    """An episode's start: the ant's xy and yaw (radians, 0 faces +x) and the goal's xy.

    Frozen (hashable, compared by value); :meth:`AntMaze.reset` takes one as ``placement=``.

    Args:
        start: the ant's torso xy, world metres.
        yaw: the ant's heading, radians.
        goal: the target's xy, world metres.

    Examples:
        >>> from vep_torchrl.envs.ant_maze import AntMaze, Placement
        >>> p = Placement(start=(0.0, -2.5), yaw=0.0, goal=(0.0, 2.5))
        >>> p == Placement((0.0, -2.5), 0.0, (0.0, 2.5)), p.goal
        (True, (0.0, 2.5))
        >>> ant = AntMaze("empty7x7", render=False)
        >>> ant.reset(placement=p)
        >>> ant.placement == p, ant.position().tolist()
        (True, [0.0, -2.5])
        >>> round(ant.distance(), 3)  # the geodesic distance to the goal, 5 m away in the open
        5.02
    """

    start: tuple[float, float]
    yaw: float
    goal: tuple[float, float]


# --------------------------------------------------------------------------- geodesic distance


def _intermediates(dy: int, dx: int) -> list[tuple[int, int]]:
    """Cells a straight move between cell centres crosses; a move is allowed only when they are
    free, so no path cuts a wall corner."""
    ay, ax, sy, sx = abs(dy), abs(dx), int(np.sign(dy)), int(np.sign(dx))
    table = {(1, 0): [], (0, 1): [], (1, 1): [(0, 1), (1, 0)], (1, 2): [(0, 1), (1, 1)], (2, 1): [(1, 0), (1, 1)]}
    return [(sy * a, sx * b) for a, b in table[(ay, ax)]]


_MOVES = [(dy, dx) for dy in range(-2, 3) for dx in range(-2, 3)
          if (abs(dy), abs(dx)) in {(1, 0), (0, 1), (1, 1), (1, 2), (2, 1)}]


def grid_geodesic(free: np.ndarray, init: np.ndarray, spacing: float = 1.0) -> np.ndarray:
    """Shortest-path distances on a grid: ``min over paths of init[source] + path length``.

    Paths join cell centres by 16-neighbour moves (the 8 neighbours and the knight moves,
    lengths 1, sqrt 2, sqrt 5 times ``spacing``) through ``free`` cells only, never cutting a
    blocked cell's corner; in open space this overestimates Euclidean distance by at most ~2.7%
    (8 neighbours: ~8%). ``init`` is ``inf`` except at the sources. Solved by vectorised
    Bellman-Ford sweeps, exact for the graph. Unreachable or blocked cells stay ``inf``.

    Args:
        free: bool ``[rows, cols]``, True where a path may go.
        init: float ``[rows, cols]``, each source's starting distance (``inf`` elsewhere).
        spacing: the length of a cell's side.

    Returns:
        float64 ``[rows, cols]``: the distances.

    Examples:
        >>> import numpy as np
        >>> from vep_torchrl.envs.ant_maze import grid_geodesic
        >>> free = np.ones((3, 3), bool)
        >>> free[1, 1] = False  # a blocked centre: paths go around it, never across its corners
        >>> init = np.full((3, 3), np.inf)
        >>> init[0, 0] = 0.0
        >>> grid_geodesic(free, init).tolist()
        [[0.0, 1.0, 2.0], [1.0, inf, 3.0], [2.0, 3.0, 4.0]]
        >>> round(float(grid_geodesic(np.ones((3, 3), bool), init)[2, 2]), 3)  # open: the diagonal, 2 sqrt 2
        2.828
    """
    free = np.asarray(free, dtype=bool)
    rows, cols = free.shape
    pad = 2
    freep = np.pad(free, pad, constant_values=False)
    dp = np.pad(np.where(free, np.asarray(init, dtype=np.float64), np.inf), pad, constant_values=np.inf)
    d = dp[pad:pad + rows, pad:pad + cols]  # a view: updates land in dp

    def shifted(a, dy, dx):
        return a[pad + dy:pad + dy + rows, pad + dx:pad + dx + cols]

    moves = []
    for dy, dx in _MOVES:
        ok = free & shifted(freep, dy, dx)
        for iy, ix in _intermediates(dy, dx):
            ok = ok & shifted(freep, iy, ix)
        moves.append((dy, dx, spacing * float(np.hypot(dy, dx)), ok))
    while True:
        changed = False
        for dy, dx, cost, ok in moves:  # pull from (i+dy, j+dx); the moves are symmetric
            cand = shifted(dp, dy, dx) + cost
            better = ok & (cand < d)
            if better.any():
                d[better] = cand[better]
                changed = True
        if not changed:
            return d.copy()


class GeodesicMap:
    """Shortest-path distance (metres) to a goal over a fine grid of a maze's floor.

    Grid cells of ``resolution`` metres whose centre lies within ``wall_margin`` of a wall are
    blocked (the ant's torso, radius 0.25 m, cannot go there); free cells within ``seed_radius``
    of the goal start at their Euclidean distance to it, the rest follow :func:`grid_geodesic`.
    Blocked cells then take the distance of the nearest free cell plus the step to it, so every
    position the ant can reach has a finite value. ``__call__`` interpolates bilinearly between
    cell centres, so the distance (and the reward, its decrease) changes smoothly as the ant
    moves rather than in 0.25 m jumps.

    Args:
        walls: bool ``[rows, cols]``, as :func:`maze_walls` gives.
        goal_xy: the goal's world xy, metres.
        xy_scale: metres per maze cell (:data:`XY_SCALE`, 2.5).
        resolution: the fine grid's cell size, metres; must divide ``xy_scale``.
        wall_margin: fine cells closer than this to a wall are blocked, metres.
        seed_radius: free cells this close to the goal start at their straight-line distance.

    Examples:
        >>> import numpy as np
        >>> from vep_torchrl.envs.ant_maze import GeodesicMap, cell_to_world, maze_walls
        >>> goal = cell_to_world([(3, 3)], (7, 7))[0]
        >>> empty = GeodesicMap(maze_walls("empty7x7"), goal)
        >>> empty.distances.shape  # 7 cells of 2.5 m at 0.25 m
        (70, 70)
        >>> round(empty(cell_to_world([(3, 5)], (7, 7))[0]), 3)  # 5 m away in the open: about 5 m
        5.02
        >>> # easy7x7a: (1, 2) and (1, 4) are 5 m apart, with a wall between them down to row 3
        >>> a, b = cell_to_world([(1, 2), (1, 4)], (7, 7))
        >>> round(GeodesicMap(maze_walls("easy7x7a"), b)(a), 3), float(np.hypot(*(a - b)))
        (16.904, 5.0)
    """

    def __init__(self, walls: np.ndarray, goal_xy, *, xy_scale: float = XY_SCALE, resolution: float = 0.25,
                 wall_margin: float = 0.25, seed_radius: float = 0.5):
        walls = np.asarray(walls, dtype=bool)
        k = xy_scale / resolution
        if resolution <= 0 or abs(k - round(k)) > 1e-9:
            raise ValueError(f"resolution must divide the cell size {xy_scale} m; got {resolution}.")
        self.resolution, self.xy_scale = float(resolution), float(xy_scale)
        self.goal = np.asarray(goal_xy, dtype=np.float64).reshape(2)
        h, w = walls.shape
        self.half = np.array([w * xy_scale / 2, h * xy_scale / 2])
        rows, cols = h * round(k), w * round(k)
        x = -self.half[0] + (np.arange(cols) + 0.5) * resolution
        y = self.half[1] - (np.arange(rows) + 0.5) * resolution
        cx, cy = np.meshgrid(x, y)  # [rows, cols] cell centres
        wall_xy = cell_to_world(np.argwhere(walls), walls.shape, xy_scale)
        gap_x = np.maximum(np.abs(cx[..., None] - wall_xy[:, 0]) - xy_scale / 2, 0.0)
        gap_y = np.maximum(np.abs(cy[..., None] - wall_xy[:, 1]) - xy_scale / 2, 0.0)
        self.wall_distance = np.hypot(gap_x, gap_y).min(-1)
        self.free = self.wall_distance >= wall_margin
        to_goal = np.hypot(cx - self.goal[0], cy - self.goal[1])
        near = self.free & (to_goal <= max(seed_radius, resolution))
        if not near.any():
            raise ValueError(f"goal {self.goal.tolist()} is within {wall_margin} m of a wall or outside the maze.")
        d = grid_geodesic(self.free, np.where(near, to_goal, np.inf), resolution)
        self.distances = self._fill_blocked(d)

    def _fill_blocked(self, d: np.ndarray) -> np.ndarray:
        blocked = ~self.free
        rows, cols = d.shape
        while True:  # 8-neighbour sweeps into blocked cells only
            dp = np.pad(d, 1, constant_values=np.inf)
            best = d.copy()
            for dy in (-1, 0, 1):
                for dx in (-1, 0, 1):
                    if dy or dx:
                        cand = dp[1 + dy:1 + dy + rows, 1 + dx:1 + dx + cols] + self.resolution * np.hypot(dy, dx)
                        best = np.where(blocked, np.minimum(best, cand), best)
            if np.array_equal(best, d):
                break
            d = best
        finite = np.isfinite(d)
        return np.where(finite, d, d[finite].max())  # only cells cut off from the goal

    def __call__(self, xy) -> float:
        res = self.resolution
        rows, cols = self.distances.shape
        u = np.clip((xy[0] + self.half[0]) / res - 0.5, 0.0, cols - 1.0)
        v = np.clip((self.half[1] - xy[1]) / res - 0.5, 0.0, rows - 1.0)
        j, i = min(int(u), cols - 2), min(int(v), rows - 2)
        fu, fv = u - j, v - i
        d = self.distances
        top = d[i, j] * (1 - fu) + d[i, j + 1] * fu
        bottom = d[i + 1, j] * (1 - fu) + d[i + 1, j + 1] * fu
        return float(top * (1 - fv) + bottom * fv)

