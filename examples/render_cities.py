"""Draw the six navigation cities side by side: a street map (buildings, the graph, the
start set within r hops of the source, the goal) and three views from each.

    python examples/render_cities.py --out docs/img/street_nav_cities.png
"""

from __future__ import annotations

import argparse

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import LineCollection

from vep_torchrl.envs.street_nav import CITY_STYLES, FacadeRenderer, StreetNav, make_city


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="docs/img/street_nav_cities.png")
    args = parser.parse_args()

    fig, axes = plt.subplots(4, len(CITY_STYLES), figsize=(3.0 * len(CITY_STYLES), 12.0))
    for j, name in enumerate(CITY_STYLES):
        city = make_city(name)
        views = FacadeRenderer(city)
        nav = StreetNav(city, views)
        ax = axes[0, j]
        walls = city.buildings.walls.reshape(-1, 2, 2)
        ax.add_collection(LineCollection(walls, colors=city.buildings.color[city.buildings.wall_building], linewidths=0.8))
        edges = [(city.xy[u], city.xy[v]) for u, nbrs in enumerate(city.neighbors) for v in nbrs if u < v]
        ax.add_collection(LineCollection(edges, colors="0.6", linewidths=0.5))
        ax.scatter(*city.xy[nav.starts].T, s=4, c="tab:red", label=f"start set (r = {nav.start_radius})")
        ax.scatter(*city.xy[city.goal], s=40, c="tab:green", marker="*", label="goal")
        ax.set_aspect("equal")
        ax.autoscale()
        ax.set_title(f"{name}: {len(city)} nodes", fontsize=10)
        ax.set_xticks([])
        ax.set_yticks([])
        if j == 0:
            ax.legend(fontsize=7, loc="lower left")
        path = city.shortest_path(city.source, city.goal)
        for i, (node, label) in enumerate([(city.source, "source"), (path[len(path) // 2], "half way"), (path[-2], "near goal")]):
            nxt = path[min(path.index(node) + 1, len(path) - 1)]
            heading = float(np.round(np.degrees(np.arctan2(*(city.xy[nxt] - city.xy[node]))) / 10) * 10 % 360)
            axes[i + 1, j].imshow(views.view(node, heading).transpose(1, 2, 0))
            axes[i + 1, j].set_title(f"{label}, heading {heading:.0f}", fontsize=8)
            axes[i + 1, j].axis("off")
    fig.tight_layout()
    fig.savefig(args.out, dpi=80)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
