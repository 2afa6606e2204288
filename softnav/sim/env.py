"""The embedded environment: Habitat's reset/step contract over the generated homes.

Observations use Habitat's keys (`rgb`, `depth`, `semantic`, `gps`, `compass`, `objectgoal`)
plus `pose` (the camera-to-world matrix the mapping code needs). Frames are rendered only when
asked for: `step(action, observe=False)` moves the agent and returns the cheap sensors alone, so
an agent that is driving to a chosen target does not pay for pixels it ignores.

Privileged state (the agent's true position, geodesics, the shortest-path follower) is reached
only through the methods named `privileged_*`: the metrics, the teacher and the path follower
use them; an agent's choice of target never does.
"""

from __future__ import annotations

import dataclasses
import math
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from softnav.geometry import EpisodeFrame, Intrinsics, MapGrid, camera_to_world, wrap_angle
from softnav.sim.config import SimConfig
from softnav.sim.hm3d import SceneFileError, ScenePaths, load_scan_mesh, resolve_scene
from softnav.sim.homes import HomeSpec
from softnav.sim.image_goals import render_image_goal
from softnav.sim.mesh import build_mesh
from softnav.sim.metrics import SubTaskMetrics
from softnav.sim.navigation import GreedyFollowerError, NavGrid, ShortestPathFollower
from softnav.sim.renderers import FrameRenderer, make_renderer
from softnav.sim.scene_mesh import SceneMesh
from softnav.sim.task import OBJECT_GOAL, SubGoal, Task
from softnav.types import ACTION_NAMES, LOOK_DOWN, LOOK_UP, MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT, EpisodeSpec

Observations = dict[str, Any]


@dataclass
class LoadedScene:
    """Everything built once per home (per floor, for a scanned scene) and shared by its episodes.

    `spec` is the generated home's description; a scanned (HM3D) scene has none, and names its
    objects' categories in `instance_categories` instead.
    """

    spec: HomeSpec | None
    mesh: SceneMesh
    renderer: FrameRenderer
    nav: NavGrid
    instance_categories: dict[int, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.spec is not None and not self.instance_categories:
            self.instance_categories = {obj.instance_id: obj.category for obj in self.spec.objects}


def is_scan_scene(scene_id: str) -> bool:
    """Whether an episode's scene_id names a scanned scene file (HM3D's ``.../name.basis.glb``)
    rather than a generated home (``seen-000``)."""
    return scene_id.endswith(".glb")


class SceneStore:
    """Loads generated homes from `<data_dir>/homes/<scene_id>.json`, and scanned scenes that an
    episode names by file (`is_scan_scene`) from under `sim.scenes_dir`; keeps the last few built.

    A scanned scene's navigability grid is built at the height of the episode's start (rounded to
    `_FLOOR_STEP`), one per floor: OVON's episodes keep start and goals on one floor.
    """

    _FLOOR_STEP = 0.1

    def __init__(self, homes_dir: Path, sim: SimConfig, capacity: int = 3, render_threads: int | None = None) -> None:
        self.homes_dir = Path(homes_dir)
        self.sim = sim
        self.capacity = capacity
        self.render_threads = render_threads
        self._cache: OrderedDict[tuple[str, float], LoadedScene] = OrderedDict()

    def path(self, scene_id: str) -> Path:
        """Where the file of scene `scene_id` lies: a generated home's JSON, or the scanned scene's
        mesh under `sim.scenes_dir` (`hm3d.resolve_scene`, which names what is missing)."""
        if is_scan_scene(scene_id):
            if not self.sim.scenes_dir:
                raise FileNotFoundError(
                    f"scene '{scene_id}' is a scene file: pass --scenes-dir DIR (or sim.scenes_dir) naming the"
                    " directory its path is relative to"
                )
            return self._resolve(scene_id).render
        return self.homes_dir / f"{scene_id}.json"

    def get(self, scene_id: str, floor_y: float = 0.0) -> LoadedScene:
        scan = is_scan_scene(scene_id)
        key = (scene_id, round(round(floor_y / self._FLOOR_STEP) * self._FLOOR_STEP, 6) if scan else 0.0)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        if scan:
            scene = self._build_scan(scene_id, key[1])
        else:
            path = self.path(scene_id)
            if not path.exists():
                raise FileNotFoundError(f"scene '{scene_id}': no home file at {path}")
            try:
                spec = HomeSpec.from_json(path.read_text())
            except (ValueError, UnicodeDecodeError) as err:
                raise SceneFileError(f"{path}: not a valid home file ({err})") from None
            scene = build_scene(spec, self.sim, self.render_threads)
        self._cache[key] = scene
        if len(self._cache) > self.capacity:
            self._cache.popitem(last=False)
        return scene

    def _resolve(self, scene_id: str) -> ScenePaths:
        return resolve_scene(Path(self.sim.scenes_dir), scene_id, self.sim.scan_up, self.sim.scan_front)

    def _build_scan(self, scene_id: str, floor_y: float) -> LoadedScene:
        if not self.sim.scenes_dir:
            raise FileNotFoundError(
                f"scene '{scene_id}' is a scene file: pass --scenes-dir DIR (or sim.scenes_dir) naming the"
                " directory its path is relative to"
            )
        same = next((s for (sid, _), s in self._cache.items() if sid == scene_id), None)  # another floor
        if same is not None:
            mesh, categories = same.mesh, same.instance_categories
        else:
            mesh, categories = load_scan_mesh(self._resolve(scene_id))
        nav = NavGrid.from_mesh(
            mesh, cell=self.sim.nav_cell, agent_radius=self.sim.agent_radius, agent_height=self.sim.agent_height,
            floor_y=floor_y, floor_tolerance=self.sim.scan_floor_tolerance, step_height=self.sim.scan_step_height,
        )  # fmt: skip
        if same is not None:
            renderer = same.renderer
        else:
            renderer = make_renderer(mesh, self.sim.renderer, threads=self.render_threads)
        return LoadedScene(spec=None, mesh=mesh, renderer=renderer, nav=nav, instance_categories=categories)


def build_scene(spec: HomeSpec, sim: SimConfig, render_threads: int | None = None) -> LoadedScene:
    mesh = build_mesh(spec)
    nav = NavGrid.from_mesh(mesh, cell=sim.nav_cell, agent_radius=sim.agent_radius, agent_height=sim.agent_height)
    renderer = make_renderer(mesh, sim.renderer, threads=render_threads)
    return LoadedScene(spec=spec, mesh=mesh, renderer=renderer, nav=nav)


def make_env(
    sim: SimConfig, data_dir: str | Path, render_threads: int | None = None, task: Task = OBJECT_GOAL
) -> NavEnv:
    """The environment for a benchmark directory and task: the one place an environment is built
    (callers then use it through `policy.protocol.NavigationEnv`). `render_threads` = 1 in each
    worker process of a parallel run."""
    return NavEnv(sim, SceneStore(Path(data_dir) / "homes", sim, render_threads=render_threads), task)


class NavEnv:
    """One agent in one home at a time; `reset(episode)` loads the episode's home."""

    def __init__(self, sim: SimConfig, scenes: SceneStore, task: Task = OBJECT_GOAL) -> None:
        self.sim = sim
        self.scenes = scenes
        self.task = task  # the goal observation, when an episode ends, the metric
        self.intrinsics = Intrinsics(sim.width, sim.height, math.radians(sim.hfov_deg))
        self._turn = math.radians(sim.turn_deg)
        self._tilt_step = math.radians(sim.tilt_deg)
        self._max_tilt = math.radians(sim.max_tilt_deg)
        self.episode: EpisodeSpec | None = None
        self.scene: LoadedScene | None = None
        self._position = np.zeros(3)
        self._yaw = 0.0
        self._tilt = 0.0
        self._steps = 0
        self._stopped = False
        self._collisions = 0
        self._metrics: SubTaskMetrics | None = None
        self._subgoals: list[SubGoal] = []
        self._subtask_steps = 0
        self._done = False
        self._goal_image: np.ndarray | None = None
        self._goal_points = np.zeros((0, 3))
        self._frame: EpisodeFrame | None = None
        self._follower: tuple[tuple[int, float], ShortestPathFollower] | None = None

    # -- Habitat's contract -------------------------------------------------------------------

    def reset(self, episode: EpisodeSpec, observe: bool = True) -> Observations:
        self.episode = episode
        self.scene = self.scenes.get(episode.scene_id, floor_y=float(episode.start_position[1]))
        start = episode.start_pose
        self._position = start.xyz.copy()
        self._yaw = start.yaw
        self._tilt = 0.0
        self._steps = 0
        self._stopped = False
        self._collisions = 0
        self._frame = EpisodeFrame(tuple(self._position), self._yaw)  # type: ignore[arg-type]
        self._follower = None  # a plan committed in the previous episode never carries over
        self._subgoals = self.task.subgoals(episode)
        nav = self.scene.nav
        self._metrics = SubTaskMetrics(
            [self._subtask_metrics(nav, goal.points) for goal in self._subgoals],
            [goal.goal_type for goal in self._subgoals],
        )
        self._done = False
        self._begin_subtask()
        return self._observe(observe)

    def _subtask_metrics(self, nav: NavGrid, points: np.ndarray) -> Any:
        return self.task.metrics(lambda p: nav.geodesic_distance(p, points), self.sim.success_distance)

    def _begin_subtask(self) -> None:
        """The next sub-task starts where the agent is: its goal, its metrics, its own step budget."""
        assert self._metrics is not None
        goal = self._subgoals[self._metrics.index]
        self._goal_points = goal.points
        self._subtask_steps = 0
        self._stopped = False
        self._goal_image = None
        self._metrics.start(self._position)

    def step(self, action: int, observe: bool = True) -> Observations:
        if self.episode is None:
            raise RuntimeError("step() before reset()")
        if self.episode_over:
            raise RuntimeError(f"step({action}) after the episode ended (STOP called or {self.sim.max_steps} steps)")
        if action not in range(len(ACTION_NAMES)):
            raise ValueError(f"action {action!r} is not one of {dict(enumerate(ACTION_NAMES))}")
        self._steps += 1
        self._subtask_steps += 1
        if action == STOP:
            self._stopped = True
        elif action == MOVE_FORWARD:
            assert self.scene is not None
            self._position, collided = self.scene.nav.try_forward(self._position, self._yaw, self.sim.forward_step)
            self._collisions += int(collided)
        elif action == TURN_LEFT:
            self._yaw = wrap_angle(self._yaw + self._turn)
        elif action == TURN_RIGHT:
            self._yaw = wrap_angle(self._yaw - self._turn)
        elif action == LOOK_UP:
            self._tilt = min(self._max_tilt, self._tilt + self._tilt_step)
        elif action == LOOK_DOWN:
            self._tilt = max(-self._max_tilt, self._tilt - self._tilt_step)
        assert self._metrics is not None
        self._metrics.update(self._position, called_stop=action == STOP)
        if self.task.episode_over(self._stopped, self._subtask_steps, self.sim.max_steps):
            self._metrics.finish(self._subtask_steps)  # STOP or the budget ends the sub-task
            if self._metrics.done:
                self._done = True
            else:
                self._begin_subtask()
        return self._observe(observe)

    @property
    def episode_over(self) -> bool:
        """Every sub-task is over (an object-goal episode has one)."""
        return self._done

    @property
    def subtask_index(self) -> int:
        """The running sub-task (the last one once the episode is over)."""
        assert self._metrics is not None, "subtask_index before reset()"
        return min(self._metrics.index, len(self._subgoals) - 1)

    @property
    def steps(self) -> int:
        return self._steps

    @property
    def steps_left(self) -> int:
        """Steps left in the running sub-task's budget (`sim.max_steps` per sub-task)."""
        return max(0, self.sim.max_steps - self._subtask_steps)

    @property
    def hfov(self) -> float:
        return self.intrinsics.hfov

    @property
    def stop_called(self) -> bool:
        """Whether the agent called STOP in the running (or, once over, the last) sub-task."""
        return self._stopped

    @property
    def collisions(self) -> int:
        return self._collisions

    def get_metrics(self) -> dict[str, float]:
        """The episode's metrics: an object-goal episode's own; a multi-goal episode's success is its
        task success (every sub-task succeeded), its SPL and SoftSPL the means over its sub-tasks,
        and each sub-task's own are in `subtask_metrics()`."""
        assert self._metrics is not None, "get_metrics() before reset()"
        if len(self._subgoals) > 1:
            from softnav.sim.metrics import episode_scores

            records = self.subtask_metrics()
            scores = episode_scores(records)
            return {
                "distance_to_goal": float(records[-1]["distance_to_goal"]),
                "success": scores["task_success"],
                "spl": scores["spl"],
                "soft_spl": scores["soft_spl"],
                "path_length": float(sum(float(r["path_length"]) for r in records)),
            }
        values = self._metrics.current()
        return {
            "distance_to_goal": values.distance_to_goal,
            "success": values.success,
            "spl": values.spl,
            "soft_spl": values.soft_spl,
            "path_length": values.path_length,
        }

    def subtask_metrics(self) -> list[dict[str, Any]]:
        """Every sub-task's metrics (`sim.metrics.SubTaskMetrics.records`). Before the episode is
        over (an agent that gave up), the running sub-task counts as it stands and those never begun
        as failed from where the agent is (no path, no success)."""
        assert self._metrics is not None and self.scene is not None, "subtask_metrics() before reset()"
        records = [dict(r) for r in self._metrics.records]
        if self._done:
            return records
        running = dataclasses.asdict(self._metrics.current())
        records.append({"goal_type": self._subgoals[len(records)].goal_type, "steps": self._subtask_steps, **running})
        for goal in self._subgoals[len(records) :]:
            distance = float(self.scene.nav.geodesic_distance(self._position, goal.points))
            records.append({
                "goal_type": goal.goal_type, "steps": 0, "distance_to_goal": distance, "success": 0.0, "spl": 0.0,
                "soft_spl": 0.0, "path_length": 0.0, "start_distance": distance,
            })  # fmt: skip
        return records

    def render(self, rgb: bool = True, depth: bool = True, semantic: bool = True) -> Observations:
        """Render the current view without stepping (the look-around of a decision uses steps)."""
        return self._render(rgb, depth, semantic)

    # -- privileged access: metrics, teacher and the path follower only -------------------------

    def privileged_state(self) -> tuple[np.ndarray, float]:
        return self._position.copy(), self._yaw

    def privileged_geodesic(self, position: np.ndarray, goals: np.ndarray | None = None) -> float:
        """Geodesic distance from `position` to `goals` (default: the episode's view points)."""
        assert self.scene is not None
        return self.scene.nav.geodesic_distance(position, self._goal_points if goals is None else goals)

    def privileged_follower_action(self, goal: np.ndarray, goal_radius: float) -> int:
        """The next action of the shortest-path follower toward `goal` (snapped to navigable space).

        Returns STOP when the goal is within `goal_radius` or unreachable; the caller decides
        whether to send it to the environment.
        """
        assert self.scene is not None
        nav = self.scene.nav
        target = nav.snap(np.asarray(goal, dtype=np.float64), island=nav.island_of(self._position) or None)
        key = (id(nav), round(goal_radius, 6))
        if self._follower is None or self._follower[0] != key:
            # one follower per scene and radius: it keeps the plan it commits to when no
            # single move gets closer, which is what keeps it from oscillating
            self._follower = (key, ShortestPathFollower(nav, self.sim.forward_step, self._turn, goal_radius))
        try:
            return self._follower[1].next_action_along(self._position, self._yaw, target)
        except GreedyFollowerError:
            return STOP

    @property
    def privileged_goal_points(self) -> np.ndarray:
        return self._goal_points.copy()

    def privileged_navigable(self) -> tuple[np.ndarray, MapGrid]:
        """The current home's true navigable cells and their grid (for drawing an episode)."""
        assert self.scene is not None, "privileged_navigable() before reset()"
        return self.scene.nav.navigable, self.scene.nav.grid

    def privileged_object_categories(self, episode: EpisodeSpec) -> dict[int, str]:
        """Each object's category by instance id in an episode's home (the teacher's labels)."""
        scene = self.scenes.get(episode.scene_id, floor_y=float(episode.start_position[1]))
        return dict(scene.instance_categories)

    def privileged_check_episodes(self, episodes: list[EpisodeSpec], tolerance: float) -> None:
        """Refuse episodes that do not fit their homes (`sim.episode_checks`); the homes built stay cached."""
        from softnav.sim.episode_checks import check_episodes

        check_episodes(episodes, self.task.root(self.scenes.homes_dir.parent), self.scenes, tolerance)

    def keep_scenes(self, n: int) -> None:
        """Keep at least `n` homes built (a worker that runs a whole split keeps every home of it)."""
        self.scenes.capacity = max(self.scenes.capacity, n)

    # -- internals ----------------------------------------------------------------------------

    def _render(self, rgb: bool, depth: bool, semantic: bool) -> Observations:
        assert self.scene is not None
        pose = camera_to_world(self._position, self._yaw, self._tilt, self.sim.camera_height)
        out = self.scene.renderer.render(
            pose,
            self.intrinsics,
            rgb=rgb,
            depth=depth,
            semantic=semantic,
            min_depth=self.sim.min_depth,
            max_depth=self.sim.max_depth,
        )
        out["pose"] = pose
        return out

    def _observe(self, render: bool) -> Observations:
        assert self._frame is not None and self.episode is not None
        xy = self._frame.to_episode(self._position)
        obs: Observations = {
            # Habitat's 2-d EpisodicGPSSensor returns [-z, x] of the start frame: [forward, right].
            "gps": np.array([xy[1], xy[0]], dtype=np.float32),
            "compass": np.array([wrap_angle(self._yaw - self._frame.yaw)], dtype=np.float32),
            "objectgoal": self._subgoals[self.subtask_index].instruction,
            "subtask": self.subtask_index,
            "step": self._steps,
            "pose": camera_to_world(self._position, self._yaw, self._tilt, self.sim.camera_height),
        }
        goal = self._subgoals[self.subtask_index]
        if goal.image is not None:
            obs["instance_imagegoal"] = self._image_goal(goal)
        if render:
            obs.update(self._render(True, True, True))
        return obs

    def _image_goal(self, goal: SubGoal) -> np.ndarray:
        """The image goal's view, rendered once per sub-task from its stored camera at this
        environment's sensor size (GOAT's image-goal sensor renders it from the same parameters)."""
        if self._goal_image is None:
            assert self.scene is not None and goal.image is not None
            self._goal_image = render_image_goal(self.scene.renderer, goal.image, self.sim.width, self.sim.height)
        return self._goal_image
