"""Plain data shared by every part of SoftNav.

These dataclasses are the contracts between parts (docs/architecture.md §2): the simulator produces
observations, mapping turns them into `Frontier`s and `SceneObject`s, the scene encoder turns
those into `SceneTokens`, a policy turns tokens into a `Decision`, and the evaluation harness
writes one `EpisodeResult` per episode. Nothing here imports torch or the rest of the project.

Coordinates follow docs/architecture.md §3: world frame is Habitat's (y up, -z forward at zero yaw),
metres and radians.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

# Habitat's discrete action ids (docs/architecture.md §3).
STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT, LOOK_UP, LOOK_DOWN = 0, 1, 2, 3, 4, 5
ACTION_NAMES = ("stop", "move_forward", "turn_left", "turn_right", "look_up", "look_down")

# Kinds of entity in a SceneTokens set.
FRONTIER, OBJECT = 0, 1


@dataclass(frozen=True)
class Pose:
    """An agent's base pose: position of the base on the floor and yaw about world +y.

    yaw = 0 looks along world -z; positive yaw turns left (counter-clockwise seen from above),
    as a Habitat quaternion rotation about +y does.
    """

    position: tuple[float, float, float]
    yaw: float

    @property
    def xyz(self) -> np.ndarray:
        return np.asarray(self.position, dtype=np.float64)

    @property
    def rotation(self) -> list[float]:
        """Habitat's quaternion [x, y, z, w] for this yaw."""
        return [0.0, math.sin(self.yaw / 2.0), 0.0, math.cos(self.yaw / 2.0)]

    @staticmethod
    def from_habitat(position: list[float], rotation: list[float]) -> Pose:
        """From Habitat's position and [x, y, z, w] quaternion (rotation about y only)."""
        x, y, z, w = (float(v) for v in rotation)
        if abs(x) > 1e-6 or abs(z) > 1e-6:
            raise ValueError(f"rotation {rotation} is not a rotation about +y; expected [0, s, 0, c]")
        return Pose(tuple(float(v) for v in position), 2.0 * math.atan2(y, w))  # type: ignore[arg-type]


@dataclass
class Frame:
    """One RGB-D(-semantic) observation with the camera pose that produced it.

    `camera_to_world` is a 4x4 matrix in the OpenGL camera convention (camera looks along its
    -z, +y up, +x right), which is what Habitat's sensors use.
    """

    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres; max_depth (or 0) where nothing was hit
    semantic: np.ndarray | None  # (H, W) int32 instance ids, 0 = background
    camera_to_world: np.ndarray  # (4, 4) float64
    hfov: float  # radians
    step: int = 0


@dataclass
class Frontier:
    """A connected boundary between explored free space and unknown space (Yamauchi)."""

    frontier_id: int
    waypoint: np.ndarray  # (3,) world position the agent can reach, on the floor
    centroid: np.ndarray  # (3,) world centroid of the frontier cells
    extent: float  # metres: length of the boundary
    unknown_area: float  # square metres of unknown space directly behind it
    cells: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int32))  # (M, 2) row, col


@dataclass
class SceneObject:
    """A persistent object instance fused from many frames by the agent's object bank.

    `instance_key` is the instance id seen in the `semantic` observation: it tells the bank
    which pixels belong together, never what the object is.
    """

    object_id: int
    instance_key: int
    points: np.ndarray  # (P, 3) float32 world points, subsampled to a cap
    colors: np.ndarray  # (P, 3) uint8
    bbox_min: np.ndarray  # (3,)
    bbox_max: np.ndarray  # (3,)
    n_views: int = 0
    n_pixels: int = 0
    first_seen: int = 0
    last_seen: int = 0

    @property
    def center(self) -> np.ndarray:
        return (self.bbox_min + self.bbox_max) / 2.0

    @property
    def size(self) -> np.ndarray:
        return self.bbox_max - self.bbox_min


@dataclass
class SceneTokens:
    """One embedding per entity from a scene encoder, frontiers first, then objects.

    `positions` are world positions (the frontier's waypoint, the object's box centre);
    `entity_ids` index back into the frontier list and the object bank respectively.
    `scores` holds an encoder's per-entity confidence where it has one (used by Rich-Text).
    """

    embeddings: Any  # (N, D) float tensor or array
    kinds: np.ndarray  # (N,) int: FRONTIER or OBJECT
    positions: np.ndarray  # (N, 3) world
    entity_ids: np.ndarray  # (N,) int
    scores: np.ndarray | None = None  # (N,) float in [0, 1]

    def __post_init__(self) -> None:
        n = len(self.kinds)
        if len(self.positions) != n or len(self.entity_ids) != n or len(self.embeddings) != n:
            raise ValueError(
                f"SceneTokens fields disagree in length: kinds {n}, positions {len(self.positions)},"
                f" entity_ids {len(self.entity_ids)}, embeddings {len(self.embeddings)}"
            )
        kinds = np.asarray(self.kinds)
        if n and np.any(np.diff(kinds) < 0):
            raise ValueError("SceneTokens must list every frontier before any object")

    @property
    def n_frontiers(self) -> int:
        return int(np.sum(np.asarray(self.kinds) == FRONTIER))

    @property
    def n_objects(self) -> int:
        return int(np.sum(np.asarray(self.kinds) == OBJECT))


@dataclass
class Decision:
    """What an agent chose at one decision step, and how it got there."""

    target: np.ndarray  # (3,) world position to drive to
    kind: int  # FRONTIER or OBJECT
    entity_id: int  # frontier_id or object_id; -1 for a rescue target
    stop_at_target: bool  # True when the target is an object: reaching it ends in STOP
    raw_output: str = ""  # the LM's text, where an LM decided
    parse_ok: bool = True  # False when the LM's answer could not be parsed (fallback used)
    rescue: bool = False  # True when no frontier existed and the rescue rule chose


@dataclass
class GoalInstance:
    """One instance of the goal category with the view points that count as reaching it."""

    object_id: int
    position: np.ndarray  # (3,)
    view_points: np.ndarray  # (V, 3) floor positions


GOAL_TYPES = ("object", "description", "image")  # GOAT-Bench's sub-task goal types


@dataclass(frozen=True)
class ImageGoal:
    """How an image goal's view was taken (habitat-lab's InstanceImageParameters): the camera's
    position and [x, y, z, w] rotation, hfov in degrees, image size [height, width], and the
    share of the frame and of the object's own pixels that the instance covers."""

    position: tuple[float, float, float]
    rotation: tuple[float, float, float, float]
    hfov: float
    image_dimensions: tuple[int, int]
    frame_coverage: float
    object_coverage: float


@dataclass
class SubTask:
    """One goal of a multi-goal episode (GOAT-Bench's `tasks` entry, SG3D's step).

    `goals` are the instances whose view points count for it: every instance of the category for
    an object goal, the one instance for a description or image goal. `text` is the goal as the
    format states it: the category, the instance's `lang_desc`, or an SG3D step sentence.
    """

    goal_type: str  # one of GOAL_TYPES
    category: str
    object_id: str | None  # the instance's id as the file writes it; None for an object goal
    text: str
    goals: list[GoalInstance]
    image: ImageGoal | None = None


@dataclass
class EpisodeSpec:
    """One OVON-style episode (docs/architecture.md §4), resolved against its goals. A multi-goal
    episode also lists its `subtasks`; then `object_category`, `goals` and `geodesic_distance`
    are its first sub-task's."""

    episode_id: str
    scene_id: str
    split: str
    start_position: tuple[float, float, float]
    start_rotation: tuple[float, float, float, float]
    object_category: str
    geodesic_distance: float
    goals: list[GoalInstance]  # of the category and of its children_object_categories, as OVON counts them
    children_object_categories: tuple[str, ...] = ()
    subtasks: tuple[SubTask, ...] = ()

    @property
    def start_pose(self) -> Pose:
        return Pose.from_habitat(list(self.start_position), list(self.start_rotation))


# Fields every result line must carry (docs/architecture.md §4).
RESULT_FIELDS = (
    "episode_id",
    "scene_id",
    "split",
    "object_category",
    "success",
    "spl",
    "soft_spl",
    "distance_to_goal",
    "path_length",
    "geodesic_distance",
    "steps",
    "decisions",
    "agent",
    "seed",
)


@dataclass
class EpisodeResult:
    """One line of a results file. No wall-clock fields: the same run gives the same lines."""

    episode_id: str
    scene_id: str
    split: str
    object_category: str
    success: float
    spl: float
    soft_spl: float
    distance_to_goal: float
    path_length: float
    geodesic_distance: float
    steps: int
    decisions: int
    agent: str
    seed: int
    parse_failures: int = 0
    rescues: int = 0
    stop_called: bool = False
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        for key in ("success", "spl", "soft_spl", "distance_to_goal", "path_length", "geodesic_distance"):
            out[key] = round(float(out[key]), 6)
        return out
