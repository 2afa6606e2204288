"""Navigability, geodesic distance and the shortest-path follower of the embedded simulator.

This is the simulator's navmesh: a boolean grid over world x/z (`geometry.MapGrid`) of where
the agent's base may stand. Geodesic distances come from the fast marching method
(scikit-fmm): on a 400 x 400 grid it costs about the same as skimage's MCP_Geometric (~60 ms)
but is within ~0.5 % of Euclidean off the grid axes, where 8-connected Dijkstra is up to 8 % long.

The follower is privileged (DESIGN.md §2): it reads the true map, as Habitat's
GreedyGeodesicFollower reads the navmesh, and only ever drives to a target chosen without it.
"""

from __future__ import annotations

import math
from collections import OrderedDict, deque
from dataclasses import dataclass, field

import numpy as np
import skfmm
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh
from scipy import ndimage

from softnav.geometry import MapGrid
from softnav.sim.scene_mesh import CEILING, FLOOR, SceneMesh
from softnav.types import MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT

_FOUR_CONNECTED = ndimage.generate_binary_structure(2, 1)
_SNAP_CACHE = 256  # off-grid points whose snapped position a NavGrid remembers
_FINE = 5  # obstacles are rasterised at cell / _FINE (odd, so map-cell centres are fine-cell centres)


class GreedyFollowerError(RuntimeError):
    """The follower cannot reach the goal from where the agent is (no path, or stuck)."""


def _as_points(points: np.ndarray, name: str) -> np.ndarray:
    """(N, 3) float64 from (3,) or (N, 3); anything else is an error naming the input."""
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] != 3 or len(arr) == 0:
        raise ValueError(
            f"{name} must be a world point (3,) or points (N, 3) with N >= 1, got shape {np.shape(points)}"
        )
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def _rasterize_segments(a: np.ndarray, b: np.ndarray, grid: MapGrid, out: np.ndarray) -> None:
    """Mark the cells 2D segments a -> b ((S, 2) as world x, z) pass through, sampled at 3/4 of a cell."""
    if len(a) == 0:
        return
    n = np.maximum(np.ceil(np.linalg.norm(b - a, axis=1) / (0.75 * grid.resolution)).astype(np.int64), 1) + 1
    seg = np.repeat(np.arange(len(a)), n)
    start = np.repeat(np.cumsum(n) - n, n)
    t = (np.arange(len(seg)) - start) / (n[seg] - 1)
    xz = a[seg] + (b[seg] - a[seg]) * t[:, None]
    cells = grid.world_to_cell(np.stack([xz[:, 0], np.zeros(len(xz)), xz[:, 1]], axis=1))
    cells = cells[grid.in_bounds(cells)]
    out[cells[:, 0], cells[:, 1]] = True


def _rasterize_areas(tris: np.ndarray, grid: MapGrid, out: np.ndarray) -> None:
    """Mark cells whose centre lies inside 2D triangles (T, 3, 2) (world x, z)."""
    for tri in tris:
        lo = grid.world_to_cell(np.array([tri[:, 0].min(), 0.0, tri[:, 1].min()]))
        hi = grid.world_to_cell(np.array([tri[:, 0].max(), 0.0, tri[:, 1].max()]))
        r0, c0 = max(int(lo[0]), 0), max(int(lo[1]), 0)
        r1, c1 = min(int(hi[0]), grid.rows - 1), min(int(hi[1]), grid.cols - 1)
        if r1 < r0 or c1 < c0:
            continue
        rows, cols = np.mgrid[r0 : r1 + 1, c0 : c1 + 1]
        centres = grid.cell_to_world(np.stack([rows, cols], axis=-1))[..., [0, 2]]
        side = []
        for i in range(3):
            p, q = tri[i], tri[(i + 1) % 3]
            side.append((q[0] - p[0]) * (centres[..., 1] - p[1]) - (q[1] - p[1]) * (centres[..., 0] - p[0]))
        side = np.stack(side)
        inside = np.all(side >= -1e-9, axis=0) | np.all(side <= 1e-9, axis=0)
        out[rows[inside], cols[inside]] = True


def _obstacle_footprint(
    mesh: SceneMesh,
    grid: MapGrid,
    floor_y: float,
    agent_height: float,
    floor_tolerance: float,
    step_height: float | None = None,
) -> np.ndarray:
    """Cells covered by the x/z shadow of any non-floor, non-ceiling face reaching into the agent's
    height band [floor_y, floor_y + agent_height): edges for vertical faces (walls), areas for the
    rest, and each object's enclosed interior, so a closed box with its bottom flush on the floor
    (which a downward ray cannot tell from floor) still blocks."""
    tri = mesh.vertices[mesh.faces].astype(np.float64)
    ys = tri[:, :, 1]
    kind = mesh.face_kind
    band = (ys.max(axis=1) >= floor_y - floor_tolerance) & (ys.min(axis=1) < floor_y + agent_height)
    if step_height is not None:  # a face lying wholly within a step of the floor is stepped over
        band &= ys.max(axis=1) > floor_y + step_height
    obstacle = band & (kind != FLOOR) & (kind != CEILING)
    flat = tri[obstacle][:, :, [0, 2]]
    blocked = np.zeros(grid.shape, bool)
    _rasterize_segments(flat[:, [0, 1, 2]].reshape(-1, 2), flat[:, [1, 2, 0]].reshape(-1, 2), grid, blocked)
    e1, e2 = flat[:, 1] - flat[:, 0], flat[:, 2] - flat[:, 0]
    area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    _rasterize_areas(flat[area > 0.25 * grid.resolution**2], grid, blocked)
    _fill_object_interiors(mesh, obstacle, grid, blocked)
    return blocked


def _fill_object_interiors(mesh: SceneMesh, obstacle: np.ndarray, grid: MapGrid, blocked: np.ndarray) -> None:
    """Fill the holes of each object instance's own footprint (an open-bottomed cabinet's inside)."""
    instances = mesh.face_instance[obstacle]
    vertices = mesh.vertices[mesh.faces[obstacle]].astype(np.float64)
    for instance in np.unique(instances[instances > 0]):
        pts = vertices[instances == instance].reshape(-1, 3)
        lo = np.maximum(grid.world_to_cell(pts.min(axis=0)) - 1, 0)
        hi = np.minimum(grid.world_to_cell(pts.max(axis=0)) + 2, np.array(grid.shape))
        if np.any(hi <= lo):
            continue
        own = np.zeros(grid.shape, bool)
        crop = (slice(lo[0], hi[0]), slice(lo[1], hi[1]))
        obj_faces = vertices[instances == instance][:, :, [0, 2]]
        _rasterize_segments(obj_faces.reshape(-1, 2), obj_faces[:, [1, 2, 0]].reshape(-1, 2), grid, own)
        blocked[crop] |= ndimage.binary_fill_holes(own[crop])


def _floor_under(
    mesh: SceneMesh, grid: MapGrid, floor_y: float, agent_height: float, floor_tolerance: float
) -> np.ndarray:
    """Cells where a ray cast down from agent height first meets a FLOOR face at floor height."""
    scene = rtcore_scene.EmbreeScene()
    TriangleMesh(scene, np.ascontiguousarray(mesh.vertices, np.float32), np.ascontiguousarray(mesh.faces, np.int32))
    rows, cols = np.mgrid[0 : grid.rows, 0 : grid.cols]
    centres = grid.cell_to_world(np.stack([rows, cols], axis=-1).reshape(-1, 2), y=floor_y + agent_height)
    centres[:, [0, 2]] += 1.37e-4  # off the exact cell lattice, so no ray runs down a triangle edge
    directions = np.zeros_like(centres)
    directions[:, 1] = -1.0
    hits = scene.run(centres.astype(np.float32), directions.astype(np.float32), output=1)
    prim = hits["primID"]
    hit_y = centres[:, 1] - hits["tfar"]
    ok = (prim >= 0) & (np.abs(hit_y - floor_y) <= floor_tolerance)
    ok[ok] = mesh.face_kind[prim[ok]] == FLOOR
    return ok.reshape(grid.shape)


@dataclass
class NavGrid:
    """Where the agent's base may stand: `navigable[row, col]` over `grid` (x columns, z rows)."""

    navigable: np.ndarray  # (rows, cols) bool
    grid: MapGrid
    floor_y: float = 0.0
    field_cache_size: int = 32
    _fields: OrderedDict[bytes, np.ndarray] = field(default_factory=OrderedDict, init=False, repr=False)
    _labels: np.ndarray | None = field(default=None, init=False, repr=False)
    _free_cells: np.ndarray | None = field(default=None, init=False, repr=False)
    _snaps: OrderedDict[tuple[bytes, int | None], np.ndarray] = field(
        default_factory=OrderedDict, init=False, repr=False
    )

    def __post_init__(self) -> None:
        self.navigable = np.asarray(self.navigable)
        if self.navigable.dtype != bool or self.navigable.shape != self.grid.shape:
            raise ValueError(
                f"NavGrid.navigable must be a bool array of the grid's shape {self.grid.shape},"
                f" got {self.navigable.dtype} {self.navigable.shape}"
            )

    @staticmethod
    def from_mesh(
        mesh: SceneMesh,
        cell: float = 0.05,
        agent_radius: float = 0.17,
        agent_height: float = 1.41,
        floor_y: float = 0.0,
        floor_tolerance: float = 0.03,
        step_height: float | None = None,
    ) -> NavGrid:
        """Cells with floor at floor height under a clear column of the agent's height, eroded by its radius."""
        if cell <= 0 or agent_radius < 0 or agent_height <= 0:
            raise ValueError(
                f"need cell > 0, agent_radius >= 0, agent_height > 0; got {cell}, {agent_radius}, {agent_height}"
            )
        if not (mesh.face_kind == FLOOR).any():
            raise ValueError("NavGrid.from_mesh: the mesh has no FLOOR faces, so nothing is navigable")
        lo, hi = mesh.bounds
        pad = 2 * cell
        grid = MapGrid(
            origin_x=float(lo[0]) - pad,
            origin_z=float(lo[2]) - pad,
            resolution=cell,
            rows=math.ceil((hi[2] - lo[2] + 2 * pad) / cell),
            cols=math.ceil((hi[0] - lo[0] + 2 * pad) / cell),
        )
        floor = _floor_under(mesh, grid, floor_y, agent_height, floor_tolerance)
        fine = MapGrid(grid.origin_x, grid.origin_z, cell / _FINE, grid.rows * _FINE, grid.cols * _FINE)
        free = np.repeat(np.repeat(floor, _FINE, axis=0), _FINE, axis=1)
        free &= ~_obstacle_footprint(mesh, fine, floor_y, agent_height, floor_tolerance, step_height)
        navigable = erode_to_cells(free, _FINE, agent_radius / fine.resolution)
        # slivers under 3 cells wide: no agent on a 30-degree heading lattice can follow them
        navigable = ndimage.binary_opening(navigable, structure=np.ones((3, 3), bool))
        return NavGrid(navigable, grid, floor_y)

    # --- where the agent may be -------------------------------------------------------------

    def is_navigable(self, points: np.ndarray) -> bool | np.ndarray:
        """Whether world point(s) (3,) or (N, 3) lie on navigable cells (a bool for one point)."""
        pts = _as_points(points, "points")
        cells = self.grid.world_to_cell(pts)
        inside = self.grid.in_bounds(cells)
        ok = np.zeros(len(pts), bool)
        ok[inside] = self.navigable[cells[inside, 0], cells[inside, 1]]
        return bool(ok[0]) if np.ndim(points) == 1 else ok

    def snap(self, point: np.ndarray, island: int | None = None) -> np.ndarray:
        """The nearest navigable world point on the floor: the point itself if navigable, else the
        centre of the nearest navigable cell; with `island`, only cells of that island count (so a
        target behind a wall snaps to the side the agent can reach)."""
        pts = _as_points(point, "point")
        if len(pts) != 1:
            raise ValueError(f"snap takes one point (3,), got {len(pts)} points")
        p = pts[0]
        if self.is_navigable(p) and (island is None or self.island_of(p) == island):
            return np.array([p[0], self.floor_y, p[2]])
        # The follower snaps its target every step; off navigable space that is a search over
        # every free cell, so the answer is kept per (point, island) (it is a pure function).
        key = (p.tobytes(), island)
        cached = self._snaps.get(key)
        if cached is None:
            cached = self._snap_off_grid(p, island)
            self._snaps[key] = cached
            if len(self._snaps) > _SNAP_CACHE:
                self._snaps.popitem(last=False)
        return cached.copy()

    def _snap_off_grid(self, p: np.ndarray, island: int | None) -> np.ndarray:
        free = self.free_cells()
        if island is not None:
            free = free[self.islands[free[:, 0], free[:, 1]] == island]
            if len(free) == 0:
                raise ValueError(f"NavGrid has no navigable cells on island {island}")
        centres = self.grid.cell_to_world(free, y=self.floor_y)
        nearest = int(np.argmin((centres[:, 0] - p[0]) ** 2 + (centres[:, 2] - p[2]) ** 2))
        return centres[nearest]

    def free_cells(self) -> np.ndarray:
        """(N, 2) (row, col) of every navigable cell; raises when there are none."""
        if self._free_cells is None:
            self._free_cells = np.argwhere(self.navigable)
        if len(self._free_cells) == 0:
            raise ValueError("NavGrid has no navigable cells")
        return self._free_cells

    @property
    def islands(self) -> np.ndarray:
        """(rows, cols) int32 labels of 4-connected navigable components (0 = not navigable)."""
        if self._labels is None:
            self._labels = ndimage.label(self.navigable, structure=_FOUR_CONNECTED)[0].astype(np.int32)
        return self._labels

    def largest_island(self) -> np.ndarray:
        """(rows, cols) bool mask of the largest navigable component."""
        labels = self.islands
        if labels.max() == 0:
            raise ValueError("NavGrid has no navigable cells")
        sizes = np.bincount(labels.ravel())
        sizes[0] = 0
        return labels == int(np.argmax(sizes))

    def island_of(self, point: np.ndarray) -> int:
        """Label of the island a world point stands on (0 when not navigable)."""
        cell = self.grid.world_to_cell(_as_points(point, "point")[0])
        return int(self.islands[cell[0], cell[1]]) if self.grid.in_bounds(cell) else 0

    def random_point(self, rng: np.random.Generator, largest_island: bool = True) -> np.ndarray:
        """A navigable cell centre drawn uniformly (on the largest island by default)."""
        mask = self.largest_island() if largest_island else self.navigable
        cells = np.argwhere(mask)
        if len(cells) == 0:
            raise ValueError("NavGrid has no navigable cells to draw from")
        return self.grid.cell_to_world(cells[int(rng.integers(len(cells)))], y=self.floor_y)

    # --- moving -----------------------------------------------------------------------------

    def forward_moves(self, position: np.ndarray, yaws: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
        """For each yaw, where a straight move of `step` ends and whether it collides: (K, 3), (K,).

        A move collides when any point of its segment (past the start) leaves navigable space;
        a colliding move does not move the agent at all (no sliding, as OVON).
        """
        pos = _as_points(position, "position")[0]
        yaws = np.atleast_1d(np.asarray(yaws, dtype=np.float64))
        dirs = np.stack([-np.sin(yaws), np.zeros_like(yaws), -np.cos(yaws)], axis=1)
        n = max(math.ceil(abs(step) / (0.5 * self.grid.resolution)), 1)
        t = np.arange(1, n + 1) / n * step
        samples = pos + dirs[:, None, :] * t[None, :, None]  # (K, n, 3)
        ok = self.is_navigable(samples.reshape(-1, 3)).reshape(len(yaws), n).all(axis=1)
        ends = np.where(ok[:, None], samples[:, -1], pos)
        ends[:, 1] = pos[1]
        return ends, ~ok

    def try_forward(self, position: np.ndarray, yaw: float, step: float) -> tuple[np.ndarray, bool]:
        """(new_position, collided) of one straight move; on collision the agent stays put."""
        ends, collided = self.forward_moves(position, np.array([yaw]), step)
        return ends[0], bool(collided[0])

    # --- geodesics --------------------------------------------------------------------------

    def distance_field(self, goals: np.ndarray) -> np.ndarray:
        """(rows, cols) metres from each cell centre to the nearest goal, inf where unreachable.

        Goals off navigable space are snapped to it first (as Habitat's pathfinder does). The
        front starts on a circle of one cell's radius around each goal, seeded with exact
        Euclidean distances, so distances are accurate below the cell size. Cached per goal set.
        """
        pts = _as_points(goals, "goals")
        key = pts.tobytes()
        cached = self._fields.get(key)
        if cached is not None:
            self._fields.move_to_end(key)
            return cached
        snapped = pts.copy()
        snapped[:, 1] = self.floor_y
        off = ~self.is_navigable(pts)
        if off.any():
            snapped[off] = np.array([self.snap(p) for p in pts[off]])
        result = self._march(snapped)
        result.flags.writeable = False
        self._fields[key] = result
        if len(self._fields) > self.field_cache_size:
            self._fields.popitem(last=False)
        return result

    def _march(self, goals: np.ndarray) -> np.ndarray:
        res = self.grid.resolution
        radius = res  # >= res / sqrt(2): at least one cell centre lies inside every seed circle
        phi = np.ones(self.grid.shape)
        window = 3
        for g in goals:
            centre = self.grid.world_to_cell(g)
            r0, c0 = max(centre[0] - window, 0), max(centre[1] - window, 0)
            r1, c1 = min(centre[0] + window + 1, self.grid.rows), min(centre[1] + window + 1, self.grid.cols)
            rows, cols = np.mgrid[r0:r1, c0:c1]
            world = self.grid.cell_to_world(np.stack([rows, cols], axis=-1))
            dist = np.hypot(world[..., 0] - g[0], world[..., 2] - g[2]) - radius
            phi[r0:r1, c0:c1] = np.minimum(phi[r0:r1, c0:c1], dist)
        masked = np.ma.MaskedArray(phi, mask=~self.navigable)
        marched = skfmm.distance(masked, dx=res)
        out = np.full(self.grid.shape, np.inf)
        valid = ~np.ma.getmaskarray(marched)
        out[valid] = np.maximum(np.asarray(marched)[valid] + radius, 0.0)
        return out

    def sample_field(self, field_: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Distance-field values at world points (N,): bilinear between finite cell centres, the
        containing cell's value next to walls, inf off navigable space."""
        pts = _as_points(points, "points")
        g = self.grid
        u = (pts[:, 0] - g.origin_x) / g.resolution - 0.5
        v = (pts[:, 2] - g.origin_z) / g.resolution - 0.5
        c0, r0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
        fu, fv = u - c0, v - r0
        rr = np.clip(np.stack([r0, r0, r0 + 1, r0 + 1], 1), 0, g.rows - 1)
        cc = np.clip(np.stack([c0, c0 + 1, c0, c0 + 1], 1), 0, g.cols - 1)
        corners = field_[rr, cc]
        weights = np.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv], 1)
        with np.errstate(invalid="ignore"):
            bilinear = np.sum(corners * weights, axis=1)
        cells = g.world_to_cell(pts)
        inside = g.in_bounds(cells)
        own = np.full(len(pts), np.inf)
        own[inside] = field_[cells[inside, 0], cells[inside, 1]]
        return np.where(np.isfinite(bilinear) & np.isfinite(own), bilinear, own)

    def geodesic_distance(self, a: np.ndarray, goals: np.ndarray) -> float:
        """Metres along navigable space from `a` (snapped onto it) to the nearest goal; inf if none reachable."""
        start = self.snap(a)
        return float(self.sample_field(self.distance_field(goals), start)[0])


def erode_to_cells(free_fine: np.ndarray, factor: int, radius_fine: float) -> np.ndarray:
    """Coarse cells whose centre is at least `radius_fine` fine cells from every blocked fine cell.

    Obstacles are rasterised `factor` (odd) times finer than the map so each coarse centre is a
    fine centre; the clearance is then measured to within one fine cell (1 cm at the defaults),
    not one map cell.
    """
    if factor % 2 != 1 or free_fine.shape[0] % factor or free_fine.shape[1] % factor:
        raise ValueError(f"erode_to_cells needs an odd factor dividing the fine shape, got {factor}, {free_fine.shape}")
    centre = factor // 2
    if radius_fine <= 0:
        return free_fine[centre::factor, centre::factor].copy()
    clearance = ndimage.distance_transform_edt(free_fine)
    return clearance[centre::factor, centre::factor] >= radius_fine - 1e-6


@dataclass
class _Plan:
    """Actions committed to by the follower's search, and the state each one is taken from."""

    goal_key: bytes
    states: list[tuple[float, float, float]]  # (x, z, yaw) before each action
    actions: list[int]


class ShortestPathFollower:
    """Habitat's GreedyGeodesicFollower contract on a NavGrid (privileged: reads the true map).

    Each step it tries a forward move at every heading reachable by turning, and heads for the
    one whose move lowers the geodesic distance most: forward if it is the current heading, else
    the shorter turn towards it. Forward moves strictly lower the distance and turns keep heading
    for the same direction, so it never oscillates. Where no single move lowers the distance
    (tight corners) a short breadth-first search over action sequences finds one that does, and
    the follower commits to that plan.
    """

    def __init__(
        self,
        nav: NavGrid,
        forward_step: float = 0.25,
        turn_angle: float = math.radians(30.0),
        goal_radius: float | None = None,
        search_budget: int = 4000,
    ) -> None:
        if forward_step <= 0 or not (0 < turn_angle <= math.pi):
            raise ValueError(f"need forward_step > 0 and 0 < turn_angle <= pi, got {forward_step}, {turn_angle}")
        self.nav = nav
        self.forward_step = float(forward_step)
        self.turn_angle = float(turn_angle)
        self.goal_radius = 0.75 * self.forward_step if goal_radius is None else float(goal_radius)
        if self.goal_radius <= 0:
            raise ValueError(f"goal_radius must be > 0, got {self.goal_radius}")
        self.search_budget = search_budget
        span = math.ceil(math.pi / self.turn_angle - 1e-9)
        # turns k > 0 are left (yaw grows), k < 0 right; ties prefer fewer turns, then left
        self._turns = sorted(range(-span, span + 1), key=lambda k: (abs(k), -k))
        self._plan: _Plan | None = None

    def next_action_along(self, position: np.ndarray, yaw: float, goal: np.ndarray) -> int:
        """STOP within goal_radius of the goal (geodesically), else the next action towards it."""
        field_ = self.nav.distance_field(goal)
        pos = _as_points(position, "position")[0]
        here = float(self.nav.sample_field(field_, pos)[0])
        if not math.isfinite(here):
            raise GreedyFollowerError(
                f"no path from {np.round(pos, 3).tolist()} to goal {np.round(np.asarray(goal), 3).tolist()}:"
                " the goal is unreachable from the agent's position (or the agent is off navigable space)"
            )
        if here <= self.goal_radius:
            self._plan = None
            return STOP
        goal_key = np.asarray(goal, dtype=np.float64).tobytes()
        planned = self._planned_action(pos, yaw, goal_key)
        if planned is not None:
            return planned
        turns = np.array(self._turns, dtype=np.float64)
        ends, collided = self.nav.forward_moves(pos, yaw + turns * self.turn_angle, self.forward_step)
        after = np.where(collided, np.inf, self.nav.sample_field(field_, ends))
        best = int(np.argmin(np.round(after, 9)))  # first minimum: fewest turns, then left
        if after[best] < here - 1e-9:
            k = self._turns[best]
            return MOVE_FORWARD if k == 0 else (TURN_LEFT if k > 0 else TURN_RIGHT)
        return self._search(pos, yaw, field_, here, goal_key)

    def find_path(self, position: np.ndarray, yaw: float, goal: np.ndarray, max_actions: int = 5000) -> list[int]:
        """The whole action sequence to the goal, ending in STOP."""
        pos = _as_points(position, "position")[0].copy()
        actions: list[int] = []
        self._plan = None
        for _ in range(max_actions):
            action = self.next_action_along(pos, yaw, goal)
            actions.append(action)
            if action == STOP:
                return actions
            pos, yaw = self._apply(pos, yaw, action)
        raise GreedyFollowerError(f"no STOP within {max_actions} actions from {np.round(position, 3).tolist()}")

    def _apply(self, pos: np.ndarray, yaw: float, action: int) -> tuple[np.ndarray, float]:
        if action == MOVE_FORWARD:
            return self.nav.try_forward(pos, yaw, self.forward_step)[0], yaw
        return pos, yaw + (self.turn_angle if action == TURN_LEFT else -self.turn_angle)

    def _planned_action(self, pos: np.ndarray, yaw: float, goal_key: bytes) -> int | None:
        """The committed plan's next action when the agent is where the plan expects it."""
        plan = self._plan
        if plan is None or plan.goal_key != goal_key:
            self._plan = None
            return None
        x, z, expected_yaw = plan.states[0]
        same = (
            abs(pos[0] - x) < 1e-6
            and abs(pos[2] - z) < 1e-6
            and abs(math.remainder(yaw - expected_yaw, math.tau)) < 1e-6
        )
        if not same:
            self._plan = None
            return None
        action = plan.actions.pop(0)
        plan.states.pop(0)
        if not plan.actions:
            self._plan = None
        return action

    def _search(self, pos: np.ndarray, yaw: float, field_: np.ndarray, here: float, goal_key: bytes) -> int:
        """Breadth-first over (position, yaw) for the shortest action sequence that lowers the distance."""
        start = (round(pos[0], 6), round(pos[2], 6), round(math.remainder(yaw, math.tau), 6))
        parents: dict[tuple[float, float, float], tuple[tuple[float, float, float], int] | None] = {start: None}
        queue = deque([(pos, yaw, start)])
        while queue and len(parents) < self.search_budget:
            p, y, key = queue.popleft()
            for action in (MOVE_FORWARD, TURN_LEFT, TURN_RIGHT):
                q, y2 = self._apply(p, y, action)
                if action == MOVE_FORWARD and np.array_equal(q, p):
                    continue
                child = (round(q[0], 6), round(q[2], 6), round(math.remainder(y2, math.tau), 6))
                if child in parents:
                    continue
                parents[child] = (key, action)
                if action == MOVE_FORWARD and self.nav.sample_field(field_, q)[0] < here - 1e-9:
                    return self._commit(parents, child, goal_key)
                queue.append((q, y2, child))
        raise GreedyFollowerError(
            f"stuck at {np.round(pos, 3).tolist()} (yaw {yaw:.3f}), {here:.3f} m from the goal: no sequence of"
            f" forward {self.forward_step} m / turn {math.degrees(self.turn_angle):.0f} deg moves lowers the"
            f" geodesic distance (goal_radius {self.goal_radius} m may be below what the step size can reach)"
        )

    def _commit(self, parents: dict, last: tuple[float, float, float], goal_key: bytes) -> int:
        states, actions = [], []
        node = last
        while parents[node] is not None:
            parent, action = parents[node]
            states.append(parent)
            actions.append(action)
            node = parent
        states.reverse()
        actions.reverse()
        first = actions.pop(0)
        states.pop(0)
        self._plan = _Plan(goal_key, states, actions) if actions else None
        return first
