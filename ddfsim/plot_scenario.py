"""Draw a scenario (obstacles, landmarks by kind, starts, exploration discs, true trajectories,
links) to a PNG with matplotlib's Agg canvas (no display, no global backend switch)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle
from matplotlib.patches import Polygon as MplPolygon

from world_server.scenario import AREA_CORNER, FREE, OBSTACLE_CORNER, Scenario

_KIND_STYLE = {
    AREA_CORNER: dict(marker="s", color="black", label="landmark: area corner"),
    OBSTACLE_CORNER: dict(marker="^", color="tab:red", label="landmark: obstacle corner"),
    FREE: dict(marker="o", color="tab:blue", label="landmark: free"),
}


def plot_scenario(
    scenario: Scenario,
    path: str | Path,
    trajectories: np.ndarray | None = None,
    links: np.ndarray | None = None,
    title: str | None = None,
) -> Path:
    """Write ``path`` (PNG) of :func:`scenario_figure`."""
    fig = scenario_figure(scenario, trajectories, links, title)
    path = Path(path)
    fig.savefig(path)
    return path


# Up to this many robots each gets a legend entry of its own; more get a colorbar of ids.
ROBOT_LEGEND_MAX = 10


def scenario_figure(
    scenario: Scenario,
    trajectories: np.ndarray | None = None,
    links: np.ndarray | None = None,
    title: str | None = None,
) -> Figure:
    """The world drawn: area, obstacles, landmarks by kind, starts (heading arrows) and
    exploration bounds; ``trajectories``: (T, N, 3) true poses per step (world frame, m,
    rad); ``links``: (L, 2) robot pairs drawn between the last poses of ``trajectories``.
    Each robot has a colour: a legend names it (robot 0, 1, ...) for up to
    ``ROBOT_LEGEND_MAX`` robots, a colorbar of robot ids for more."""
    n = scenario.robots
    size = scenario.size
    inches = 8.0 if n <= 10 else 11.0
    # Extra width for the legend outside the axes.
    fig = Figure(figsize=(inches + 3.0, inches), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    # Marker sizes shrink with the area so a 100 m world stays readable.
    scale = float(np.clip(np.sqrt(20.0 / size), 0.45, 1.0))
    crowded = n > 10
    ax.add_patch(
        MplPolygon(
            [[0, 0], [size, 0], [size, size], [0, size]],
            closed=True, fill=False, edgecolor="black", linewidth=1.2,
        )
    )
    for i, c in enumerate(scenario.obstacle_corners):
        ax.add_patch(
            MplPolygon(
                c, closed=True, facecolor="0.55", edgecolor="0.25", linewidth=0.8,
                label="obstacle" if i == 0 else None, zorder=2,
            )
        )
    colors = _robot_colors(n)
    if scenario.exploration_radius is not None:
        for i in range(n):
            ax.add_patch(
                Circle(
                    scenario.starts[i, :2], scenario.exploration_radius, fill=False,
                    linestyle="--", linewidth=0.7, edgecolor=colors[i], alpha=0.6, zorder=1,
                    label="exploration bound" if i == 0 else None,
                )
            )
    if trajectories is not None and len(trajectories):
        traj = np.asarray(trajectories)
        for i in range(n):
            ax.plot(traj[:, i, 0], traj[:, i, 1], color=colors[i],
                    linewidth=0.6 if crowded else 0.9, alpha=0.7 if crowded else 0.85, zorder=3)
        last = traj[-1]
        if links is not None and len(links):
            seg = np.stack([last[links[:, 0], :2], last[links[:, 1], :2]], axis=1)
            ax.add_collection(
                LineCollection(seg, colors="black" if crowded else "goldenrod",
                               linewidths=0.5 if crowded else 1.2,
                               alpha=0.45 if crowded else 0.9, zorder=4,
                               label=f"links at step {len(traj) - 1}")
            )
        ax.scatter(last[:, 0], last[:, 1], s=26 * scale, c=colors, marker="o",
                   edgecolors="black", linewidths=0.4, zorder=6)
    lm, kinds = scenario.landmarks, scenario.landmark_kinds
    for kind, style in _KIND_STYLE.items():
        sel = kinds == kind
        if np.any(sel):
            ax.scatter(lm[sel, 0], lm[sel, 1], s=28 * scale, zorder=5, linewidths=0,
                       **style)
    # Starts as arrows of a fixed fraction of the area.
    arrow = (0.02 if crowded else 0.035) * size
    st = scenario.starts
    ax.quiver(
        st[:, 0], st[:, 1], np.cos(st[:, 2]) * arrow, np.sin(st[:, 2]) * arrow,
        color=colors, angles="xy", scale_units="xy", scale=1.0, width=0.003,
        headwidth=3.5, headlength=4, headaxislength=3.5, zorder=7,
    )
    pad = 0.03 * size
    ax.set_xlim(-pad, size + pad)
    ax.set_ylim(-pad, size + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, linewidth=0.3, alpha=0.5)
    if title:
        ax.set_title(title)
    handles, labels = ax.get_legend_handles_labels()
    handles.append(Line2D([], [], color="tab:purple", marker=r"$\rightarrow$", linestyle="",
                          markersize=12))
    labels.append("robot start (heading)")
    if trajectories is not None:
        handles.append(Line2D([], [], color="tab:purple", linewidth=1.0))
        labels.append("true trajectory")
        handles.append(Line2D([], [], color="tab:purple", marker="o", markeredgecolor="black",
                              linestyle=""))
        labels.append("robot at the last step")
    legend = ax.legend(handles, labels, loc="upper left", bbox_to_anchor=(1.01, 1.0),
                       fontsize=8, framealpha=0.9)
    if n <= ROBOT_LEGEND_MAX:
        ax.add_artist(legend)  # a second legend would replace the first otherwise
        robots = [Line2D([], [], color=colors[i], linewidth=2.0) for i in range(n)]
        ax.legend(robots, [f"robot {i}" for i in range(n)], loc="lower left",
                  bbox_to_anchor=(1.01, 0.0), fontsize=8, framealpha=0.9, title="colour",
                  title_fontsize=8)
    else:
        from matplotlib.cm import ScalarMappable
        from matplotlib.colors import ListedColormap, Normalize

        # The robots' own colours, one band per id.
        mappable = ScalarMappable(norm=Normalize(vmin=-0.5, vmax=n - 0.5),
                                  cmap=ListedColormap(colors))
        bar = fig.colorbar(mappable, ax=ax, location="right", fraction=0.03, pad=0.01,
                           shrink=0.45, anchor=(0.0, 0.0),
                           ticks=np.unique(np.linspace(0, n - 1, 6).round()))
        bar.set_label("robot id (colour)", fontsize=8)
        bar.ax.tick_params(labelsize=8)
    fig.tight_layout()
    return fig


def _robot_colors(n: int) -> np.ndarray:
    from matplotlib import colormaps

    cmap = colormaps["tab10" if n <= 10 else "turbo"]
    if n <= 10:
        return np.array([cmap(i) for i in range(n)])
    return np.array([cmap(x) for x in np.linspace(0.05, 0.95, n)])
