"""Configuration of the agent's own map, frontiers and object bank."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class MappingConfig:
    """Occupancy map from depth, frontier detection and the object bank. Metres unless named."""

    resolution: float = 0.05
    size_cells: int = 640
    floor_clearance: float = 0.15
    agent_height: float = 1.41
    agent_radius: float = 0.17
    max_depth: float = 10.0  # depth at or beyond this is "no return" (the renderer writes max_depth on a miss)
    # Square metres of frontier cells (cell count x resolution^2): 0.02 keeps a frontier of
    # about 0.4 m at 5 cm cells. (The first draft's 0.25 would have dropped every doorway.)
    frontier_min_area: float = 0.02
    frontier_visited_radius: float = 0.5
    bank_capacity: int = 400
    points_per_object: int = 256
    min_object_pixels: int = 20
    # Occupancy update.
    pixel_stride: int = 2  # use every n-th depth pixel in rows and columns (speed; see benchmarks/mapping.py)
    no_return_carve_range: float = 3.0  # depth (m) up to which a ray with no return still carves free space
    max_pose_jump: float = 1.0  # metres the camera may move between consecutive updates; <= 0 disables
    drops_are_obstacles: bool = True  # points more than floor_clearance below the floor block the way
    # Frontiers.
    frontier_unknown_radius: float = 1.0  # unknown cells within this distance of a frontier count as behind it
    frontier_match_radius: float = 1.0  # FrontierTracker: centroids this close keep the same id
    # Object bank.
    object_voxel_size: float = 0.02  # points are subsampled to one per voxel of this size
