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


@dataclass
class PerceptionConfig:
    """Where object instances come from (`softnav.mapping.segmenter`). Metres unless named.

    `ground-truth` reads the simulator's instance ids (which no camera gives); `geometric`
    segments depth + RGB + pose alone, as on a robot. The geometric settings were chosen on
    frames of train homes (`scripts/tune_segmenter.py`).
    """

    segmenter: str = "ground-truth"  # "ground-truth" | "geometric"
    stride: int = 2  # segment every n-th pixel in rows and columns; labels are upsampled
    min_depth: float = 0.1
    max_range: float = 5.0  # depth beyond this is not segmented (a D435i's depth is poor past ~5 m)
    floor_band: float = 0.05  # points this close above the floor (or below it) are floor
    ceiling_min_height: float = 2.0  # horizontal surfaces above this are ceiling (or a door's lintel)
    depth_jump: float = 0.05  # neighbours join when their depths differ by less than this share
    chroma_jump: float = 0.03  # ... and their (r, g) chromaticity by less than this
    min_region_pixels: int = 12  # at the segmenter's stride
    wall_max_normal_y: float = 0.2  # a wall's normals are horizontal (median |n_y| below this)
    plane_normal_deg: float = 20.0  # walls are found among planes: neighbours whose normals turn less
    wall_min_width: float = 1.5  # a vertical plane at least this wide along the floor is a wall,
    wall_min_height: float = 2.2  # ... or at least this tall (walls are 2.6 m, furniture at most 2.1 m),
    wall_min_share: float = 0.7  # ... or covering at least this share of the frame (a wall up close)
    merge_gap: float = 0.15  # touching regions of one colour this close in 3D are one object
    seam_pixels: int = 2  # pixels on no plane within this many steps of structure join it
    fusion_voxel: float = 0.1  # voxel size of the cross-frame instance fusion
    fusion_overlap: float = 0.25  # share of a region's voxels one instance must own to take its key
