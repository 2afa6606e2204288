"""Episodes checked against their homes before a run starts, so a bad one is refused, not run.

An episode whose start lies outside its home or inside a wall runs to the step limit, and one
whose stored geodesic no longer matches its home gives a wrong SPL; neither is visible in the
results. So before any episode runs, each is checked against the home it names: the home file
exists and loads, the start is inside the home and navigable, and the stored geodesic matches
the one recomputed from the start to the goals' view points within a tolerance.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from softnav.errors import SoftNavError
from softnav.sim.env import SceneStore
from softnav.sim.episode_files import content_path
from softnav.types import EpisodeSpec


class EpisodeCheckError(SoftNavError, ValueError):
    """An episode does not fit its home (missing home, bad start, stale geodesic)."""


def check_episodes(episodes: Iterable[EpisodeSpec], data_dir: Path, scenes: SceneStore, tolerance: float) -> None:
    """Raise `EpisodeCheckError` naming the episode file and episode of the first bad one."""
    if not isinstance(tolerance, (int, float)) or not 0 <= tolerance < float("inf"):
        raise EpisodeCheckError(f"eval.geodesic_tolerance {tolerance!r}: expected a number of metres >= 0")
    by_scene: dict[str, list[EpisodeSpec]] = {}
    for episode in episodes:
        by_scene.setdefault(episode.scene_id, []).append(episode)
    for scene_id, group in by_scene.items():  # one home built at a time
        where = f"{content_path(data_dir, group[0].split, scene_id)}: episode '{group[0].episode_id}'"
        if not scenes.path(scene_id).is_file():
            raise EpisodeCheckError(f"{where}: its scene file {scenes.path(scene_id)} does not exist")
        for episode in group:
            scene = scenes.get(scene_id, floor_y=float(episode.start_position[1]))  # a scan: per floor
            lo, hi = scene.mesh.bounds
            where = f"{content_path(data_dir, episode.split, scene_id)}: episode '{episode.episode_id}'"
            start = np.asarray(episode.start_position, dtype=np.float64)
            if not (np.all(start[[0, 2]] >= lo[[0, 2]]) and np.all(start[[0, 2]] <= hi[[0, 2]])):
                raise EpisodeCheckError(
                    f"{where}: start {episode.start_position} lies outside its home (x in [{lo[0]:.2f}, {hi[0]:.2f}],"
                    f" z in [{lo[2]:.2f}, {hi[2]:.2f}])"
                )
            if not scene.nav.is_navigable(start):
                raise EpisodeCheckError(
                    f"{where}: start {episode.start_position} is not navigable (inside a wall or furniture)"
                )
            goals = np.concatenate([goal.view_points for goal in episode.goals])
            recomputed = scene.nav.geodesic_distance(start, goals)
            if not np.isfinite(recomputed):
                raise EpisodeCheckError(f"{where}: no view point of its goal is reachable from the start")
            if abs(recomputed - episode.geodesic_distance) > tolerance:
                raise EpisodeCheckError(
                    f"{where}: stored geodesic_distance {episode.geodesic_distance:.4f} m, but {recomputed:.4f} m"
                    f" recomputed on its home (eval.geodesic_tolerance {tolerance:g} m)"
                )
