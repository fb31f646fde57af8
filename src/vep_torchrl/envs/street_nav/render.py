"""Views of a city without OpenGL: cylindrical panoramas cropped at the agent's heading.

Every node has a 360-degree panorama of ``pano_width`` columns (column ``c`` looks along
compass bearing ``c * 360 / pano_width``) and ``height`` rows; the agent's view is the
``width`` columns centred on its heading (84 of 504 columns: a 60-degree field of view).
A view is computed column by column, so rendering only the view's columns and cropping a
whole panorama give identical pixels; ``cache`` keeps the panoramas of the most recently
visited nodes (turning in place then costs a crop).

:class:`FacadeRenderer` ray-casts a procedural city's building footprints in numpy: per
column the nearest wall, then per pixel sky, facade (with windows and edges), sidewalk or
road, faded into the horizon with distance.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np

from .city import City

__all__ = ["FacadeRenderer", "PanoramaSource"]


class PanoramaSource:
    """Panoramas of a city's nodes, and views cropped from them.

    Subclasses implement :meth:`columns`. Headings must lie on the panorama's column grid
    (multiples of ``360 / pano_width`` degrees; the navigation task turns in 10-degree
    steps, 14 columns of 504).

    Args:
        city: the city.
        width, height: the view's size in pixels.
        pano_width: columns of a full panorama (a multiple of 36).
        cache: how many nodes' panoramas to keep (0: render each view's columns only).

    Examples:
        >>> import numpy as np
        >>> from vep_torchrl.envs.street_nav import City, PanoramaSource
        >>> class NodeShade(PanoramaSource):  # red: the node, green: the panorama column
        ...     def columns(self, node, cols):
        ...         out = np.zeros((3, self.height, len(cols)), dtype=np.uint8)
        ...         out[0], out[1] = node, cols % 256
        ...         return out
        >>> xy = np.array([[0.0, 0.0], [0.0, 10.0], [0.0, 20.0]])
        >>> neighbors = [np.array([1]), np.array([0, 2]), np.array([1])]
        >>> city = City("line", ["n0", "n1", "n2"], xy, np.zeros(3), neighbors, goal=2)
        >>> views = NodeShade(city, width=6, height=4, pano_width=36, cache=2)
        >>> view = views.view(1, 90.0)  # facing east: columns 6 to 11 of 36, centred on 9
        >>> view.shape, view[0, 0].tolist(), view[1, 0].tolist()
        ((3, 4, 6), [1, 1, 1, 1, 1, 1], [6, 7, 8, 9, 10, 11])
        >>> views.view_columns(0.0).tolist(), views.panorama(1).shape
        ([33, 34, 35, 0, 1, 2], (3, 4, 36))
        >>> views.view(1, 5.0)
        Traceback (most recent call last):
        ...
        ValueError: heading 5.0 is not on the panorama's grid of 10 degrees.
    """

    def __init__(self, city: City, *, width: int = 84, height: int = 84, pano_width: int = 504, cache: int = 0):
        if pano_width % 36 or not 0 < width <= pano_width or height < 1:
            raise ValueError(f"need 0 < width <= pano_width, pano_width a multiple of 36 and height >= 1; got {width}, {pano_width}, {height}.")
        if cache < 0:
            raise ValueError(f"cache counts panoramas and must be >= 0, got {cache}.")
        self.city, self.width, self.height, self.pano_width, self.cache_size = city, int(width), int(height), int(pano_width), int(cache)
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self.focal = pano_width / (2 * np.pi)  # pixels per radian, the same both ways
        #: tangent of each row's elevation angle (row 0 at the top)
        self.row_slope = (height / 2 - np.arange(height) - 0.5) / self.focal

    def columns(self, node: int, cols: np.ndarray) -> np.ndarray:
        """uint8 ``[3, height, len(cols)]``: the panorama of ``node`` at columns ``cols``."""
        raise NotImplementedError

    def panorama(self, node: int) -> np.ndarray:
        """The whole panorama of ``node`` (uint8 ``[3, height, pano_width]``)."""
        if node in self._cache:
            self._cache.move_to_end(node)
            return self._cache[node]
        pano = self.columns(node, np.arange(self.pano_width))
        if self.cache_size:
            self._cache[node] = pano
            while len(self._cache) > self.cache_size:
                self._cache.popitem(last=False)
        return pano

    def view_columns(self, heading: float) -> np.ndarray:
        centre = heading * self.pano_width / 360.0
        if abs(centre - round(centre)) > 1e-6:
            raise ValueError(f"heading {heading} is not on the panorama's grid of {360 / self.pano_width:g} degrees.")
        return (round(centre) - self.width // 2 + np.arange(self.width)) % self.pano_width

    def view(self, node: int, heading: float) -> np.ndarray:
        """uint8 ``[3, height, width]``: what the agent sees at ``node`` facing ``heading``."""
        cols = self.view_columns(heading)
        if self.cache_size:
            return self.panorama(node)[:, :, cols]
        return self.columns(node, cols)


class FacadeRenderer(PanoramaSource):
    """A numpy ray-caster of a procedural city's buildings (see the module docstring).

    Args:
        city: a city with ``buildings`` and ``style`` (from :func:`generate_city`).
        camera_height: metres above the road.
        max_range: walls farther than this from a node are not drawn (the horizon is).
        sidewalk: metres of sidewalk in front of each facade.
        **kwargs: :class:`PanoramaSource`'s.

    Examples:
        >>> import numpy as np
        >>> from vep_torchrl.envs.street_nav import FacadeRenderer, make_city
        >>> city = make_city("WallStreet", blocks=(3, 3))  # a small test city
        >>> views = FacadeRenderer(city, cache=4)
        >>> view = views.view(city.source, 90.0)
        >>> view.shape, view.dtype
        ((3, 84, 84), dtype('uint8'))
        >>> np.array_equal(view, views.panorama(city.source)[:, :, views.view_columns(90.0)])
        True
        >>> np.array_equal(FacadeRenderer(city).view(city.source, 90.0), view)  # no cache: the same pixels
        True
    """

    def __init__(self, city: City, *, camera_height: float = 2.5, max_range: float = 220.0, sidewalk: float = 3.0, **kwargs):
        if city.buildings is None or city.style is None:
            raise ValueError(f"city {city.name!r} has no procedural buildings to ray-cast; real StreetLearn cities use their own panoramas.")
        super().__init__(city, **kwargs)
        self.camera_height, self.max_range, self.sidewalk = float(camera_height), float(max_range), float(sidewalk)
        angles = np.radians(np.arange(self.pano_width) * 360.0 / self.pano_width)
        self._dirs = np.stack([np.sin(angles), np.cos(angles)], axis=-1)  # (east, north) per column
        b, style = city.buildings, city.style
        self._p0, self._edge = b.walls[:, :2], b.walls[:, 2:] - b.walls[:, :2]
        self._length = np.hypot(*self._edge.T)
        # outward normals: footprints wind counter-clockwise in the unrotated plan, and
        # rotation keeps the winding
        self._normal = np.stack([self._edge[:, 1], -self._edge[:, 0]], -1) / self._length[:, None]
        self._shade = 0.72 + 0.28 * (self._normal @ np.array([0.6, 0.8]))
        self._height, self._color, self._window = b.height[b.wall_building], b.color[b.wall_building], b.window[b.wall_building]
        slope = self.row_slope
        zenith, horizon = np.asarray(style.sky[0]), np.asarray(style.sky[1])
        up = np.clip(slope / max(float(slope.max()), 1e-9), 0.0, 1.0)[:, None]
        self._sky = (horizon + (zenith - horizon) * up)  # [H, 3]
        self._horizon, self._fog = horizon, float(style.fog)
        self._road, self._walk, self._window_color = np.asarray(style.road), np.asarray(style.sidewalk), np.asarray(style.window_color)
        below = slope < 0
        with np.errstate(divide="ignore"):
            self._ground = np.where(below, self.camera_height / np.where(below, -slope, 1.0), np.inf)  # [H] metres
        self._near: dict[int, np.ndarray] = {}

    def _walls_near(self, node: int) -> np.ndarray:
        """The walls some panorama column of ``node`` sees first (computed once per node).

        Candidates are the walls within range that face the node (from outside a box only
        those can be hit first); the nearest hit of every one of the panorama's columns
        then names the visible ones. A view's columns are panorama columns, so casting
        them against the visible walls finds exactly the walls all candidates would.
        """
        if node not in self._near:
            candidates = self._candidates(node)
            dist, k, _ = self._cast(node, np.arange(self.pano_width), candidates)
            self._near[node] = np.unique(candidates[k[np.isfinite(dist)]])
        return self._near[node]

    def _candidates(self, node: int) -> np.ndarray:
        o = self.city.xy[node]
        s = np.clip(((o - self._p0) * self._edge).sum(-1) / self._length**2, 0.0, 1.0)
        d = np.hypot(*(self._p0 + s[:, None] * self._edge - o).T)
        facing = ((o - self._p0) * self._normal).sum(-1) > 0
        return np.flatnonzero((d < self.max_range) & facing)

    def _cast(self, node: int, cols: np.ndarray, walls: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per column: the distance to the nearest of ``walls`` (inf: none), its index in
        ``walls`` and where along it (0-1) the ray hits."""
        o, d = self.city.xy[node], self._dirs[cols]  # [C, 2]
        w, e = self._p0[walls] - o, self._edge[walls]  # [S, 2]
        denom = d[:, :1] * e[:, 1] - d[:, 1:] * e[:, 0]  # [C, S]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (w[:, 0] * e[:, 1] - w[:, 1] * e[:, 0]) / denom
            s = (w[:, 0] * d[:, 1:] - w[:, 1] * d[:, :1]) / denom
        hit = (denom != 0) & (t > 0.05) & (s >= 0) & (s <= 1)
        t = np.where(hit, t, np.inf)
        if not len(walls):
            return np.full(len(cols), np.inf), np.zeros(len(cols), dtype=np.int64), np.zeros(len(cols))
        k = t.argmin(1)
        rows = np.arange(len(cols))
        return t[rows, k], k, s[rows, k]

    def columns(self, node: int, cols: np.ndarray) -> np.ndarray:
        walls = self._walls_near(node)
        dist, k, along = self._cast(node, cols, walls)
        seen = np.isfinite(dist)
        wall = walls[k] if len(walls) else k
        u = np.where(seen, along, 0.0) * self._length[wall]  # metres along the facade

        z = self.camera_height + self.row_slope[:, None] * np.where(seen, dist, 0.0)  # [H, C] height of the hit
        on_wall = seen & (z >= 0) & (z <= self._height[wall])
        spacing, floor = self._window[wall, 0], self._window[wall, 1]
        fu, fz = (u / spacing) % 1.0, (z / floor[None]) % 1.0
        window = on_wall & (z > floor) & (fu > 0.28) & (fu < 0.72) & (fz > 0.3) & (fz < 0.8)
        edge = (u < 0.35) | (u > self._length[wall] - 0.35)
        facade = self._color[wall] * self._shade[wall, None] * np.where(edge, 0.7, 1.0)[:, None]  # [C, 3]
        fade = np.exp(-np.where(seen, dist, np.inf) / self._fog)[:, None]
        facade = facade * fade + self._horizon * (1 - fade)
        window_rgb = self._window_color * fade + self._horizon * (1 - fade)

        ground = self._ground[:, None]  # [H, 1]
        reach = np.where(seen, dist, np.inf)[None]
        on_ground = ~on_wall & (ground < reach)
        walk = on_ground & seen[None] & (reach - np.where(on_ground, ground, 0.0) < self.sidewalk)
        gfade = np.exp(-ground / self._fog)[..., None]
        road = self._road * gfade + self._horizon * (1 - gfade)
        side = self._walk * gfade + self._horizon * (1 - gfade)

        img = np.broadcast_to(self._sky[:, None], (self.height, len(cols), 3)).copy()
        img = np.where(on_ground[..., None], road, img)
        img = np.where(walk[..., None], side, img)
        img = np.where(on_wall[..., None], facade[None], img)
        img = np.where(window[..., None], window_rgb[None], img)
        return np.ascontiguousarray((img * 255.0 + 0.5).astype(np.uint8).transpose(2, 0, 1))
