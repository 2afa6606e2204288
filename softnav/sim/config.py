"""Configuration of the embedded simulator, its homes and its episode datasets."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from softnav._configbase import ConfigError

RENDERERS = ("auto", "gl", "embree")  # values of SimConfig.renderer


@dataclass
class SimConfig:
    """Embodiment and sensors (docs/architecture.md §3: OVON's Stretch config). Angles in degrees."""

    width: int = 360
    height: int = 640
    hfov_deg: float = 42.0
    camera_height: float = 1.31
    agent_height: float = 1.41
    agent_radius: float = 0.17
    forward_step: float = 0.25
    turn_deg: float = 30.0
    tilt_deg: float = 30.0
    max_tilt_deg: float = 60.0
    min_depth: float = 0.0
    max_depth: float = 10.0
    max_steps: int = 500
    success_distance: float = 0.25
    nav_cell: float = 0.05
    renderer: str = "auto"  # auto | gl | embree: rasterise on EGL where it can (sim/renderers.py)
    # scanned (HM3D) scenes: where the files episodes name by path live (`--scenes-dir`), and how
    # their floor is read: surfaces within `scan_floor_tolerance` of the start's height are floor,
    # and a face lying wholly within `scan_step_height` above it (a rug, a threshold) is stepped
    # over, as OVON's navmesh climbs 0.10 m
    scenes_dir: str = ""
    scan_floor_tolerance: float = 0.1
    scan_step_height: float = 0.1
    # the scans' stage frame (their files' up and front directions, as Habitat-Sim's stage `up` and
    # `front`); empty: read from the scene dataset config under `scenes_dir` (sim/hm3d.py), else
    # Habitat-Sim's default for a .glb stage (z up, y front: HM3D's and MP3D's frame)
    scan_up: tuple[float, ...] = ()
    scan_front: tuple[float, ...] = ()

    def check_scan_frame(self, where: str = "sim") -> None:
        """Both of scan_up and scan_front or neither, a frame `frame_problem` accepts."""
        if not self.scan_up and not self.scan_front:
            return
        if not self.scan_up or not self.scan_front:
            raise ConfigError(
                f"{where}: set both sim.scan_up and sim.scan_front (got {list(self.scan_up)} and"
                f" {list(self.scan_front)}), e.g. sim.scan_up=[0,0,1] sim.scan_front=[0,1,0]"
            )
        problem = frame_problem(self.scan_up, self.scan_front)
        if problem:
            raise ConfigError(f"{where}: sim.scan_up / sim.scan_front: {problem}")


def frame_problem(up: tuple[float, ...], front: tuple[float, ...]) -> str:
    """Why `up` and `front` do not describe a stage frame (3 finite numbers each, non-zero,
    perpendicular), or "" when they do: the one check of a frame read from settings or a file."""
    vectors = (tuple(up), tuple(front))
    if any(len(v) != 3 or not all(isinstance(x, (int, float)) and math.isfinite(x) for x in v) for v in vectors):
        return f"up {list(up)} and front {list(front)} must be 3 finite numbers each"
    norms = [math.sqrt(sum(x * x for x in v)) for v in vectors]
    if min(norms) < 1e-9:
        return f"up {list(up)} and front {list(front)} must be non-zero"
    if abs(sum(a * b for a, b in zip(*vectors, strict=True))) / (norms[0] * norms[1]) > 1e-6:
        return f"up {list(up)} and front {list(front)} must be perpendicular"
    return ""


@dataclass
class HomeConfig:
    """Procedural homes: how many rooms, how large, how furnished."""

    min_rooms: int = 6  # large enough that the order of exploration decides success in 500 steps
    max_rooms: int = 11
    wall_height: float = 2.6
    wall_thickness: float = 0.1
    door_width: float = 0.9
    objects_per_room: tuple[int, int] = (4, 8)
    door_height: float = 2.1
    room_area: tuple[float, float] = (10.0, 17.0)  # mean room area is drawn from this range, m²
    min_room_side: float = 2.0
    clear_path: float = 0.6  # free corridor width kept between a room's doors and to each object
    door_clearance: float = 0.8  # depth kept empty in front of each door opening, each side
    goal_boost: float = 3.0  # evaluation homes: weight of goal-list categories vs distractors
    min_goal_categories: int = 4  # evaluation homes hold at least this many goal categories
    train_seen_boost: float = 3.0  # train homes: weight of the val_seen names vs the training-only ones


@dataclass
class DatasetConfig:
    """How many homes and episodes each split holds (docs/architecture.md §6)."""

    homes: dict[str, int] = field(
        default_factory=lambda: {"train": 40, "val_seen": 12, "val_seen_synonyms": 12, "val_unseen": 12}
    )
    episodes_per_home: int = 12
    min_geodesic: float = 5.0  # starts out of sight of the goal, typically rooms away
    max_geodesic: float = 30.0
    view_point_radius: float = 1.0


@dataclass
class MultiGoalConfig:
    """GOAT-Bench- and SG3D-style episodes on the benchmark's homes (`sim/multigoal.py`)."""

    goat_episodes_per_home: int = 3  # 12 evaluation homes per split: 36 episodes per split
    goat_tasks: tuple[int, int] = (5, 10)  # sub-tasks per episode, inclusive (GOAT-Bench's 5-10)
    sg3d_episodes_per_home: int = 9  # 12 val homes: 108 episodes
    sg3d_steps: tuple[int, int] = (3, 5)  # steps per activity, inclusive
    image_goals_per_instance: int = 2
    image_dimensions: tuple[int, int] = (320, 180)  # height, width of a stored image goal's camera
    min_frame_coverage: float = 0.01  # an image goal's instance covers at least this share of the frame
    min_object_coverage: float = 0.25  # and the view shows at least this share of the instance
    near: float = 1.5  # metres, box to box: "next to" in a description
