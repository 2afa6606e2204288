"""Figures: an episode seen from above, the paper's paired per-episode SPL plot, and SR / SPL per
agent and split with their confidence intervals.

Drawn with matplotlib's Agg backend (no display), in metres: the top-down map is placed on
world x (horizontal) and z (vertical, growing downward like map rows) through `MapGrid`, so
world points are plotted as they are, never converted by hand.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

from softnav.evaluate.stats import mean_ci, pair_records
from softnav.evaluate.tables import agent_label, count_once, split_rank
from softnav.geometry import MapGrid
from softnav.types import Frontier

_WALL, _FREE, _EXPLORED = (0.25, 0.25, 0.28), (0.86, 0.86, 0.84), (0.62, 0.80, 0.95)
COLOR_A, COLOR_B = "tab:blue", "tab:red"  # the paper: blue = baseline (A), red = SoftNav (B)


def _points(name: str, value: Any, allow_empty: bool = True) -> np.ndarray:
    """(N, 3) float world points, or a clear error."""
    array = np.asarray(value, dtype=np.float64)
    if array.ndim == 1 and array.shape[0] == 3:
        array = array[None, :]
    if array.ndim != 2 or array.shape[1] != 3 or (array.shape[0] == 0 and not allow_empty):
        raise ValueError(
            f"{name} must be world points of shape (N, 3){'' if allow_empty else ', N >= 1'}, got {array.shape}"
        )
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} holds non-finite coordinates")
    return array


def _mask(name: str, value: Any, grid: MapGrid) -> np.ndarray:
    array = np.asarray(value)
    if array.shape != grid.shape:
        raise ValueError(f"{name} must have the grid's shape {grid.shape}, got {array.shape}")
    if array.dtype != bool:
        raise ValueError(f"{name} must be a boolean mask, got dtype {array.dtype}")
    return array


def _extent(grid: MapGrid) -> tuple[float, float, float, float]:
    """imshow extent (left, right, bottom, top) in world x/z of the grid's outer cell edges."""
    corners = grid.cell_to_world(np.array([[0, 0], [grid.rows - 1, grid.cols - 1]]))
    half = grid.resolution / 2.0
    return (corners[0, 0] - half, corners[1, 0] + half, corners[1, 2] + half, corners[0, 2] - half)


def _scale_length(span: float) -> float:
    """A round scale-bar length, about a fifth of the map's width."""
    for length in (0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0):
        if length >= span / 5.0:
            return length
    return 100.0


def plot_episode_topdown(
    navigable: np.ndarray,
    grid: MapGrid,
    path: np.ndarray,
    start: np.ndarray,
    goals: np.ndarray,
    out_png: str | os.PathLike[str],
    explored: np.ndarray | None = None,
    frontiers: Sequence[Frontier] | np.ndarray | None = None,
    targets: np.ndarray | None = None,
    title: str = "",
    frontier_grid: MapGrid | None = None,
) -> Path:
    """Draw one episode from above: map, explored area, frontiers, chosen targets, path, start, goals.

    Masks are (rows, cols) bool over `grid`; points are world (N, 3). `frontiers` is a list of
    `Frontier` or an (F, 3) array of waypoints. A Frontier's boundary cells are drawn only when
    `frontier_grid` (the agent map's grid, in which those cells are indexed) is given.
    Returns the PNG path.
    """
    navigable = _mask("navigable", navigable, grid)
    path_xyz = _points("path", path)
    start_xyz = _points("start", start, allow_empty=False)[0]
    goals_xyz = _points("goals", goals)
    image = np.empty((*grid.shape, 3))
    image[:] = _WALL
    image[navigable] = _FREE
    handles: list[Any] = [Patch(color=_FREE, label="navigable"), Patch(color=_WALL, label="obstacle / outside")]
    if explored is not None:
        image[navigable & _mask("explored", explored, grid)] = _EXPLORED
        handles.append(Patch(color=_EXPLORED, label="explored"))

    left, right, bottom, top = _extent(grid)
    fig, ax = plt.subplots(figsize=(7.0, 7.0 * grid.rows / max(grid.cols, 1) + 0.6), dpi=120)
    ax.imshow(image, extent=(left, right, bottom, top), interpolation="nearest")

    if frontiers is not None:
        if isinstance(frontiers, np.ndarray):
            waypoints = _points("frontiers", frontiers)
        else:
            waypoints = np.array([f.waypoint for f in frontiers], dtype=np.float64).reshape(-1, 3)
            cells = [f.cells for f in frontiers if len(f.cells)]
            if cells and frontier_grid is not None:
                cell_xyz = frontier_grid.cell_to_world(np.concatenate(cells))
                ax.scatter(cell_xyz[:, 0], cell_xyz[:, 2], s=2, color="tab:orange", alpha=0.6, linewidths=0)
        ax.scatter(waypoints[:, 0], waypoints[:, 2], s=30, marker="D", color="tab:orange", edgecolors="black", zorder=4)
        handles.append(Line2D([], [], marker="D", color="tab:orange", markeredgecolor="black", ls="", label="frontier"))
    if targets is not None:
        target_xyz = _points("targets", targets)
        ax.scatter(target_xyz[:, 0], target_xyz[:, 2], s=60, marker="X", color="tab:purple", zorder=5)
        for i, point in enumerate(target_xyz, start=1):
            ax.annotate(str(i), (point[0], point[2]), xytext=(4, 4), textcoords="offset points", fontsize=7)
        handles.append(Line2D([], [], marker="X", color="tab:purple", ls="", label="chosen target (in order)"))
    if len(path_xyz):
        ax.plot(path_xyz[:, 0], path_xyz[:, 2], color="tab:red", lw=1.8, zorder=6)
        handles.append(Line2D([], [], color="tab:red", lw=1.8, label="path"))
    ax.scatter([start_xyz[0]], [start_xyz[2]], s=90, marker="o", color="tab:green", edgecolors="black", zorder=7)
    handles.append(Line2D([], [], marker="o", color="tab:green", markeredgecolor="black", ls="", label="start"))
    if len(goals_xyz):
        ax.scatter(goals_xyz[:, 0], goals_xyz[:, 2], s=140, marker="*", color="gold", edgecolors="black", zorder=7)
        handles.append(Line2D([], [], marker="*", color="gold", markeredgecolor="black", ls="", ms=12, label="goal"))

    length = _scale_length(right - left)
    ax.add_artist(
        AnchoredSizeBar(ax.transData, length, f"{length:g} m", "lower right", pad=0.4, color="black", frameon=True)
    )
    ax.set_xlim(left, right)
    ax.set_ylim(bottom, top)
    ax.set_xlabel("world x (m)")
    ax.set_ylabel("world z (m)")
    ax.set_aspect("equal")
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    if title:
        ax.set_title(title)
    return _save(fig, out_png)


def _save(fig: Any, out_png: str | os.PathLike[str]) -> Path:
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, bbox_inches="tight")
    plt.close(fig)
    return out


def plot_per_episode_spl(
    a_lines: Sequence[Mapping[str, Any]],
    b_lines: Sequence[Mapping[str, Any]],
    out_png: str | os.PathLike[str],
    label_a: str = "A",
    label_b: str = "B",
    title: str = "",
) -> Path:
    """Paired per-episode SPL, as in the paper's per-episode figure (red B, blue A).

    Episodes are grouped as shared successes, only-B, only-A, and sorted by B's SPL (then A's)
    within each group; each pair is joined by a thin line, and each group's mean SPLs are
    written above it. Both runs must hold the same episodes.
    """
    _, recs_a, recs_b = pair_records(a_lines, b_lines, label_a, label_b)
    spl_a = np.array([float(r["spl"]) for r in recs_a])
    spl_b = np.array([float(r["spl"]) for r in recs_b])
    ok_a = np.array([float(r["success"]) > 0.5 for r in recs_a])
    ok_b = np.array([float(r["success"]) > 0.5 for r in recs_b])
    groups = [
        ("both succeed", ok_a & ok_b),
        (f"only {label_b}", ok_b & ~ok_a),
        (f"only {label_a}", ok_a & ~ok_b),
        ("neither", ~ok_a & ~ok_b),
    ]
    fig, ax = plt.subplots(figsize=(max(6.0, min(16.0, 0.06 * len(spl_a) + 4.0)), 3.8), dpi=120)
    x0, n_labels = 0, 0
    for name, member in groups:
        index = np.flatnonzero(member)
        if not index.size:
            continue
        index = index[np.lexsort((-spl_a[index], -spl_b[index]))]
        xs = np.arange(x0, x0 + index.size)
        ax.vlines(xs, spl_a[index], spl_b[index], color="0.75", lw=0.8, zorder=1)
        ax.scatter(xs, spl_a[index], s=14, color=COLOR_A, zorder=2)
        ax.scatter(xs, spl_b[index], s=14, color=COLOR_B, zorder=3)
        if x0 > 0:
            ax.axvline(x0 - 0.5, color="0.4", ls="--", lw=0.8)
        if name == "both succeed":
            detail = f"\n{label_b} {spl_b[index].mean():.3f} / {label_a} {spl_a[index].mean():.3f}"
        elif name == "neither":
            detail = ""
        else:
            winner = spl_b if name == f"only {label_b}" else spl_a
            detail = f"\nSPL {winner[index].mean():.3f}"
        narrow = index.size < 0.2 * len(spl_a)
        ax.text(
            x0 + (index.size - 1) / 2.0,
            1.13 if narrow and n_labels % 2 else 1.03,
            f"{name} (n={index.size}){detail}",
            ha="center",
            va="bottom",
            fontsize=7,
        )
        n_labels += 1
        x0 += index.size
    ax.set_xlim(-1, max(x0, 1))
    ax.set_ylim(-0.03, 1.3)
    ax.set_yticks(np.linspace(0.0, 1.0, 6))
    ax.set_xlabel("episode (grouped by outcome, sorted by SPL)")
    ax.set_ylabel("SPL")
    handles = [
        Line2D([], [], marker="o", color=COLOR_B, ls="", label=f"{label_b} (mean {spl_b.mean():.3f})"),
        Line2D([], [], marker="o", color=COLOR_A, ls="", label=f"{label_a} (mean {spl_a.mean():.3f})"),
    ]
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2, fontsize=8, frameon=False)
    if title:
        ax.set_title(title)
    return _save(fig, out_png)


def plot_summary(
    records: Sequence[Mapping[str, Any]],
    out_png: str | os.PathLike[str],
    confidence: float = 0.95,
    resamples: int = 2000,
    seed: int = 0,
) -> Path:
    """SR and SPL (%) of each agent on each split, as bars with a bootstrap CI of the mean over
    that row's episodes: the table of `softnav table` as a picture, so overlapping intervals are
    seen at once. Rows are grouped as the table groups them (an episode counts once per row)."""
    rows: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    seen: set[tuple[str, ...]] = set()
    for record in records:
        key = (agent_label(record), str(record["split"]))
        count_once(seen, key, str(record["episode_id"]), f"split {key[1]!r}")
        rows.setdefault(key, []).append(record)
    if not rows:
        raise ValueError("plot_summary needs at least one result line")
    agents = sorted({a for a, _ in rows})
    splits = sorted({s for _, s in rows}, key=split_rank)
    width = 0.8 / len(agents)
    colours = plt.get_cmap("tab10" if len(agents) <= 10 else "tab20")
    fig, axes = plt.subplots(1, 2, figsize=(max(7.0, 2.2 * len(splits) + 0.35 * len(agents)) * 2, 4.2), dpi=110)
    for ax, metric, name in zip(axes, ("success", "spl"), ("SR", "SPL"), strict=True):
        for i, agent in enumerate(agents):
            labelled = False
            for j, split in enumerate(splits):
                members = rows.get((agent, split))
                if not members or any(r.get(metric) is None for r in members):  # e.g. an imported run's
                    continue
                values = np.array([float(r[metric]) for r in members]) * 100.0
                mean = float(values.mean())
                low, high = mean_ci(values, resamples, confidence, seed)
                x = j - 0.4 + width * (i + 0.5)
                ax.bar(x, mean, width * 0.9, color=colours(i), label=None if labelled else agent)
                ax.errorbar(x, mean, yerr=[[mean - low], [high - mean]], color="0.2", capsize=2, lw=0.8)
                labelled = True
        ax.set_xticks(range(len(splits)))
        ax.set_xticklabels([f"{s}\n(n = {', '.join(sorted({str(len(v)) for (a, t), v in rows.items() if t == s}))})"
                            for s in splits], fontsize=8)  # fmt: skip
        ax.set_ylabel(f"{name} (%)")
        ax.set_ylim(0, 100)
        ax.grid(axis="y", color="0.9")
        ax.set_axisbelow(True)
    axes[0].legend(loc="upper center", bbox_to_anchor=(1.1, -0.16), ncol=min(3, len(agents)), fontsize=8, frameon=False)
    fig.suptitle(f"SR and SPL per agent and split; bars: {confidence:.0%} bootstrap CI of the mean over episodes")
    return _save(fig, out_png)
