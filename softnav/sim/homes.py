"""Procedural homes: rooms joined by door openings, furnished where things belong.

A home is a rectangle cut into `min_rooms`-`max_rooms` rooms (6-11 by default) by recursive
splits, joined by door openings along shared walls into one connected layout, then furnished
room by room from the hand-curated priors in `vocabulary.py` (a stove in the kitchen) with looks
from `appearance.py`. Placement
keeps what navigation needs: objects never overlap, never stand in front of a door, and every
room keeps a `clear_path`-wide corridor linking its doors and passing near each object.

Which names may appear follows the split (docs/architecture.md §6): val_seen homes hold val_seen
names only; train homes hold them (weighted by `train_seen_boost`) and the training-only names,
never an evaluation-only name; val_seen_synonyms and val_unseen homes hold their goal list plus
val_seen distractors. Everything is drawn from one RNG seeded by (scene_id, split, seed), and floats
are rounded to millimetres as they are made, so a spec survives its JSON round trip exactly.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from softnav.sim.appearance import instance_look, support_surface
from softnav.sim.config import HomeConfig
from softnav.sim.vocabulary import (
    FLAT,
    FREE,
    MOUNTED,
    ON,
    ROOM_TYPES,
    WALL,
    category_prior,
    distractor_categories,
    goal_categories,
    home_categories,
)

FORMAT_VERSION = 1
AGENT_HEIGHT = 1.41  # objects whose bottom is lower than this block the agent's body
GAP = 0.03  # minimum gap between two objects' boxes
Rect = tuple[float, float, float, float]  # x0, z0, x1, z1 (world, metres)

_FLOOR_COLORS = {
    "bedroom": (168, 132, 96),
    "bathroom": (205, 210, 212),
    "kitchen": (190, 182, 168),
    "living_room": (150, 112, 78),
    "dining_room": (160, 120, 86),
    "office": (120, 118, 112),
    "hallway": (176, 160, 136),
}
_WALL_COLORS = ((232, 228, 218), (220, 226, 230), (236, 226, 206), (214, 222, 210), (228, 220, 226))


def _r(x: float) -> float:
    return round(float(x), 3)


def quarter_cos_sin(yaw: float) -> tuple[float, float]:
    """cos and sin of a yaw, exact for quarter turns: yaws are stored rounded to 1e-3, and an
    object turned by a rounded quarter must still fit its axis-aligned bounds."""
    quarter = round(yaw / (math.pi / 2.0))
    if abs(yaw - quarter * math.pi / 2.0) < 2e-3:
        return ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))[quarter % 4]
    return math.cos(yaw), math.sin(yaw)


@dataclass
class Room:
    """An axis-aligned room; `rect` runs along the centre lines of its walls."""

    index: int
    type: str
    rect: Rect
    floor_color: tuple[int, int, int]

    @property
    def area(self) -> float:
        return (self.rect[2] - self.rect[0]) * (self.rect[3] - self.rect[1])

    def interior(self, wall_thickness: float) -> Rect:
        """The floor inside the walls' faces."""
        t = wall_thickness / 2.0
        x0, z0, x1, z1 = self.rect
        return (x0 + t, z0 + t, x1 - t, z1 - t)


@dataclass
class Door:
    """A door opening (no leaf) in the wall between two rooms.

    `normal` is the axis the wall faces: "x" for a wall on the line x = center[0] (the opening
    spans z), "z" for a wall on the line z = center[1] (the opening spans x).
    """

    rooms: tuple[int, int]
    center: tuple[float, float]  # x, z on the wall's centre line
    normal: str
    width: float
    height: float

    def span(self) -> tuple[float, float]:
        """The opening's extent along its wall."""
        c = self.center[1] if self.normal == "x" else self.center[0]
        return (c - self.width / 2.0, c + self.width / 2.0)


@dataclass
class HomeObject:
    """One object instance. `size` is its box in its own frame (width x, height y, depth z);
    `yaw` (a multiple of pi/2) turns it about +y, so that it faces where an agent at that yaw
    would look (its back is at local +z); `center` is the world centre of its box."""

    instance_id: int
    category: str
    room: int
    center: tuple[float, float, float]
    size: tuple[float, float, float]
    yaw: float
    family: str
    color: tuple[int, int, int]
    placement: str
    support: int = 0  # instance id of the furniture it stands on, 0 if none

    def extent(self) -> tuple[float, float, float]:
        """World-axis extents of its box (x, y, z)."""
        w, h, d = self.size
        quarter = round(self.yaw / (math.pi / 2.0)) % 2
        return (d, h, w) if quarter else (w, h, d)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """World axis-aligned box (min, max)."""
        c, e = np.asarray(self.center), np.asarray(self.extent()) / 2.0
        return c - e, c + e

    def footprint(self) -> Rect:
        lo, hi = self.bounds()
        return (float(lo[0]), float(lo[2]), float(hi[0]), float(hi[2]))


@dataclass
class HomeSpec:
    """A whole home: structure, doors and objects. Equal homes serialise to equal bytes."""

    scene_id: str
    split: str
    seed: int
    wall_height: float
    wall_thickness: float
    wall_color: tuple[int, int, int]
    ceiling_color: tuple[int, int, int]
    rooms: list[Room]
    doors: list[Door]
    objects: list[HomeObject] = field(default_factory=list)
    version: int = FORMAT_VERSION

    @property
    def area(self) -> float:
        return float(sum(r.area for r in self.rooms))

    def bounds(self) -> Rect:
        rects = np.array([r.rect for r in self.rooms])
        return (float(rects[:, 0].min()), float(rects[:, 1].min()), float(rects[:, 2].max()), float(rects[:, 3].max()))

    def categories(self) -> list[str]:
        """Distinct categories present, sorted."""
        return sorted({o.category for o in self.objects})

    def object(self, instance_id: int) -> HomeObject:
        for o in self.objects:
            if o.instance_id == instance_id:
                return o
        raise KeyError(f"home {self.scene_id} has no object with instance id {instance_id}")

    def to_json(self) -> str:
        """Sorted keys, millimetre floats, no whitespace: equal homes give equal bytes."""
        data = {
            "version": self.version,
            "scene_id": self.scene_id,
            "split": self.split,
            "seed": self.seed,
            "wall_height": _r(self.wall_height),
            "wall_thickness": _r(self.wall_thickness),
            "wall_color": list(self.wall_color),
            "ceiling_color": list(self.ceiling_color),
            "rooms": [
                {"index": r.index, "type": r.type, "rect": [_r(v) for v in r.rect], "floor_color": list(r.floor_color)}
                for r in self.rooms
            ],
            "doors": [
                {
                    "rooms": list(d.rooms),
                    "center": [_r(v) for v in d.center],
                    "normal": d.normal,
                    "width": _r(d.width),
                    "height": _r(d.height),
                }
                for d in self.doors
            ],
            "objects": [
                {
                    "instance_id": o.instance_id,
                    "category": o.category,
                    "room": o.room,
                    "center": [_r(v) for v in o.center],
                    "size": [_r(v) for v in o.size],
                    "yaw": _r(o.yaw),
                    "family": o.family,
                    "color": list(o.color),
                    "placement": o.placement,
                    "support": o.support,
                }
                for o in self.objects
            ],
        }
        return json.dumps(data, sort_keys=True, separators=(",", ":"))

    @staticmethod
    def from_json(text: str) -> HomeSpec:
        """Parse `to_json` output; a clear ValueError names what is missing or malformed."""
        try:
            data = json.loads(text)
        except (json.JSONDecodeError, TypeError) as err:
            raise ValueError(f"HomeSpec.from_json: not valid JSON ({err})") from None
        try:
            return _spec_from_dict(data)
        except (KeyError, TypeError, ValueError, IndexError) as err:
            msg = err.args[0] if isinstance(err, KeyError) and err.args else err
            raise ValueError(f"HomeSpec.from_json: malformed home ({msg})") from None


def _need(d: object, key: str, where: str) -> object:
    if not isinstance(d, dict):
        raise ValueError(f"{where} is {type(d).__name__}, expected an object")
    if key not in d:
        raise ValueError(f"{where} lacks key {key!r}")
    return d[key]


def _floats(v: object, n: int, where: str) -> tuple[float, ...]:
    if not isinstance(v, list) or len(v) != n or not all(isinstance(x, (int, float)) for x in v):
        raise ValueError(f"{where} is {v!r}, expected a list of {n} numbers")
    return tuple(float(x) for x in v)


def _rgb(v: object, where: str) -> tuple[int, int, int]:
    if not isinstance(v, list) or len(v) != 3 or not all(isinstance(x, int) and 0 <= x <= 255 for x in v):
        raise ValueError(f"{where} is {v!r}, expected three integers 0-255")
    return (v[0], v[1], v[2])


def _spec_from_dict(data: dict) -> HomeSpec:
    version = _need(data, "version", "home")
    if version != FORMAT_VERSION:
        raise ValueError(f"home version is {version!r}, expected {FORMAT_VERSION}")
    rooms = []
    for i, r in enumerate(_need(data, "rooms", "home")):  # type: ignore[arg-type]
        w = f"rooms[{i}]"
        rooms.append(
            Room(
                int(_need(r, "index", w)),  # type: ignore[arg-type]
                str(_need(r, "type", w)),
                _floats(_need(r, "rect", w), 4, f"{w}.rect"),  # type: ignore[arg-type]
                _rgb(_need(r, "floor_color", w), f"{w}.floor_color"),
            )
        )
        if rooms[-1].type not in ROOM_TYPES:
            raise ValueError(f"{w}.type is {rooms[-1].type!r}, expected one of {ROOM_TYPES}")
    doors = []
    for i, d in enumerate(_need(data, "doors", "home")):  # type: ignore[arg-type]
        w = f"doors[{i}]"
        pair = _need(d, "rooms", w)
        if not isinstance(pair, list) or len(pair) != 2 or not all(isinstance(x, int) for x in pair):
            raise ValueError(f"{w}.rooms is {pair!r}, expected two room indices")
        normal = _need(d, "normal", w)
        if normal not in ("x", "z"):
            raise ValueError(f"{w}.normal is {normal!r}, expected 'x' or 'z'")
        doors.append(
            Door(
                (pair[0], pair[1]),
                _floats(_need(d, "center", w), 2, f"{w}.center"),  # type: ignore[arg-type]
                normal,  # type: ignore[arg-type]
                float(_need(d, "width", w)),  # type: ignore[arg-type]
                float(_need(d, "height", w)),  # type: ignore[arg-type]
            )
        )
    objects = []
    for i, o in enumerate(_need(data, "objects", "home")):  # type: ignore[arg-type]
        w = f"objects[{i}]"
        objects.append(
            HomeObject(
                instance_id=int(_need(o, "instance_id", w)),  # type: ignore[arg-type]
                category=str(_need(o, "category", w)),
                room=int(_need(o, "room", w)),  # type: ignore[arg-type]
                center=_floats(_need(o, "center", w), 3, f"{w}.center"),  # type: ignore[arg-type]
                size=_floats(_need(o, "size", w), 3, f"{w}.size"),  # type: ignore[arg-type]
                yaw=float(_need(o, "yaw", w)),  # type: ignore[arg-type]
                family=str(_need(o, "family", w)),
                color=_rgb(_need(o, "color", w), f"{w}.color"),
                placement=str(_need(o, "placement", w)),
                support=int(_need(o, "support", w)),  # type: ignore[arg-type]
            )
        )
    return HomeSpec(
        scene_id=str(_need(data, "scene_id", "home")),
        split=str(_need(data, "split", "home")),
        seed=int(_need(data, "seed", "home")),  # type: ignore[arg-type]
        wall_height=float(_need(data, "wall_height", "home")),  # type: ignore[arg-type]
        wall_thickness=float(_need(data, "wall_thickness", "home")),  # type: ignore[arg-type]
        wall_color=_rgb(_need(data, "wall_color", "home"), "wall_color"),
        ceiling_color=_rgb(_need(data, "ceiling_color", "home"), "ceiling_color"),
        rooms=rooms,
        doors=doors,
        objects=objects,
        version=FORMAT_VERSION,
    )


# ----------------------------------------------------------------------------- layout


def _rng(scene_id: str, split: str, seed: int) -> np.random.Generator:
    """A stable RNG per home (not Python's salted hash)."""
    digest = hashlib.sha256(f"softnav-home|{scene_id}|{split}|{seed}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little"))


def _q(x: float, step: float = 0.05) -> float:
    return _r(round(x / step) * step)


def _bsp(rng: np.random.Generator, rect: Rect, n: int, min_side: float) -> list[Rect] | None:
    """Cut `rect` into n rooms by recursive axis-aligned splits; None if a room came out too thin."""
    x0, z0, x1, z1 = rect
    if min(x1 - x0, z1 - z0) < min_side - 1e-9:
        return None
    if n == 1:
        return [rect]
    across_x = (x1 - x0) >= (z1 - z0)
    if rng.random() < 0.2:
        across_x = not across_x
    n1 = n // 2 if rng.random() < 0.5 else (n + 1) // 2
    frac = n1 / n * rng.uniform(0.85, 1.15)
    if across_x:
        cut = _q(x0 + frac * (x1 - x0))
        a, b = (x0, z0, cut, z1), (cut, z0, x1, z1)
    else:
        cut = _q(z0 + frac * (z1 - z0))
        a, b = (x0, z0, x1, cut), (x0, cut, x1, z1)
    left, right = _bsp(rng, a, n1, min_side), _bsp(rng, b, n - n1, min_side)
    return None if left is None or right is None else left + right


def _shared_wall(a: Rect, b: Rect) -> tuple[str, float, float, float] | None:
    """(normal, line, lo, hi) of the wall segment two rooms share, if any."""
    eps = 1e-6
    for normal, ia, ib, lo_i, hi_i in (("x", 2, 0, 1, 3), ("x", 0, 2, 1, 3), ("z", 3, 1, 0, 2), ("z", 1, 3, 0, 2)):
        if abs(a[ia] - b[ib]) < eps:
            lo, hi = max(a[lo_i], b[lo_i]), min(a[hi_i], b[hi_i])
            if hi > lo + eps:
                return normal, a[ia], lo, hi
    return None


def _assign_types(rng: np.random.Generator, rects: list[Rect]) -> list[str]:
    """Living room largest, hallway most elongated, bathrooms smallest, the rest at random."""
    n = len(rects)
    extras = ["bedroom", "office", "dining_room", "hallway", "bathroom", "bedroom"]
    weights = np.array([3.0, 2.0, 2.0, 2.0, 1.5, 1.0])
    p = weights / weights.sum()
    picked = list(rng.choice(extras, size=min(n - 4, len(extras)), replace=False, p=p)) if n > 4 else []
    if n - 4 > len(extras):  # big homes: the extra room types repeat
        picked += list(rng.choice(extras, size=n - 4 - len(extras), replace=True, p=p))
    wanted = ["living_room", "kitchen", "bathroom", "bedroom", *picked]
    free = list(range(n))
    types: list[str | None] = [None] * n
    area = [(r[2] - r[0]) * (r[3] - r[1]) for r in rects]
    aspect = [max(r[2] - r[0], r[3] - r[1]) / min(r[2] - r[0], r[3] - r[1]) for r in rects]
    for kind, key in (("hallway", lambda i: -aspect[i]), ("living_room", lambda i: -area[i])):
        if kind in wanted:
            i = min(free, key=key)
            types[i] = kind
            free.remove(i)
            wanted.remove(kind)
    for _ in range(wanted.count("bathroom")):
        i = min(free, key=lambda j: area[j])
        types[i] = "bathroom"
        free.remove(i)
        wanted.remove("bathroom")
    order = rng.permutation(len(free))
    for k, kind in zip(order, wanted, strict=True):
        types[free[k]] = kind
    return [str(t) for t in types]


def _doors(rng: np.random.Generator, rects: list[Rect], types: list[str], config: HomeConfig) -> list[Door] | None:
    """A random spanning tree over rooms that share enough wall, grown from the living room and
    preferring hubs (hallway, living room) over bathrooms, plus an occasional extra door."""
    n = len(rects)
    margin = 0.25
    need = config.door_width + 2 * margin
    walls = {}
    for i in range(n):
        for j in range(i + 1, n):
            w = _shared_wall(rects[i], rects[j])
            if w is not None and w[3] - w[2] >= need:
                walls[(i, j)] = w
    hub = {"hallway": 4.0, "living_room": 3.0, "dining_room": 1.5, "bathroom": 0.15}
    tree = {types.index("living_room")}
    chosen: list[tuple[int, int]] = []
    while len(tree) < n:
        edges = [e for e in walls if (e[0] in tree) != (e[1] in tree)]
        if not edges:
            return None
        weight = []
        for i, j in edges:
            inside, outside = (i, j) if i in tree else (j, i)
            weight.append(hub.get(types[inside], 1.0) * (0.4 if types[outside] == "hallway" else 1.0))
        p = np.array(weight) / sum(weight)
        e = edges[int(rng.choice(len(edges), p=p))]
        chosen.append(e)
        tree.update(e)
    for e in sorted(walls):
        if e not in chosen and "bathroom" not in (types[e[0]], types[e[1]]) and rng.random() < 0.25:
            chosen.append(e)
    doors = []
    for i, j in sorted(chosen):
        normal, line, lo, hi = walls[(i, j)]
        a, b = lo + margin + config.door_width / 2, hi - margin - config.door_width / 2
        c = _q(rng.uniform(a, max(a, b)))
        center = (line, c) if normal == "x" else (c, line)
        doors.append(
            Door((i, j), (_r(center[0]), _r(center[1])), normal, _r(config.door_width), _r(config.door_height))
        )
    return doors


def _layout(rng: np.random.Generator, config: HomeConfig) -> tuple[list[Room], list[Door]]:
    n = int(rng.integers(config.min_rooms, config.max_rooms + 1))
    for _ in range(200):
        total = max(41.0, n * rng.uniform(*config.room_area))
        aspect = rng.uniform(1.0, 1.7)
        w, d = _q(math.sqrt(total * aspect), 0.1), _q(math.sqrt(total / aspect), 0.1)
        rects = _bsp(rng, (_r(-w / 2), _r(-d / 2), _r(w / 2), _r(d / 2)), n, config.min_room_side)
        if rects is None or min((r[2] - r[0]) * (r[3] - r[1]) for r in rects) < 4.5:
            continue
        types = _assign_types(rng, rects)
        doors = _doors(rng, rects, types, config)
        if doors is None:
            continue
        rooms = []
        for i, (rect, kind) in enumerate(zip(rects, types, strict=True)):
            jitter = rng.integers(-10, 11, size=3)
            color = tuple(int(np.clip(c + j, 0, 255)) for c, j in zip(_FLOOR_COLORS[kind], jitter, strict=True))
            rooms.append(Room(i, kind, rect, color))  # type: ignore[arg-type]
        return rooms, doors
    raise RuntimeError(f"could not lay out a connected home with {n} rooms in 200 tries; check HomeConfig")


# ----------------------------------------------------------------------------- furnishing


def _overlap(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray], gap: float) -> bool:
    return bool(np.all(a[0] < b[1] + gap) and np.all(b[0] < a[1] + gap))


def _rect_overlap(a: Rect, b: Rect) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def door_zones(spec_rooms: list[Room], doors: list[Door], room: int, depth: float) -> list[Rect]:
    """Floor kept empty in front of each of a room's doors: the opening plus 0.1 m a side,
    `depth` deep into the room."""
    x0, z0 = spec_rooms[room].rect[:2]
    zones = []
    for d in doors:
        if room not in d.rooms:
            continue
        lo, hi = d.span()
        lo, hi = lo - 0.1, hi + 0.1
        if d.normal == "x":
            line = d.center[0]
            zones.append((line, lo, line + depth, hi) if abs(line - x0) < 1e-6 else (line - depth, lo, line, hi))
        else:
            line = d.center[1]
            zones.append((lo, line, hi, line + depth) if abs(line - z0) < 1e-6 else (lo, line - depth, hi, line))
    return zones


class _Room:
    """Furnishing state of one room: its free floor, door seeds and placed objects."""

    RES = 0.05

    def __init__(self, room: Room, doors: list[Door], rooms: list[Room], home: Rect, config: HomeConfig) -> None:
        self.room, self.config = room, config
        self.interior = room.interior(config.wall_thickness)
        self.zones = door_zones(rooms, doors, room.index, config.door_clearance)
        x0, z0, x1, z1 = self.interior
        self.shape = (round((z1 - z0) / self.RES), round((x1 - x0) / self.RES))
        self.blocked = np.zeros(self.shape, bool)
        self.seeds = []
        for d in doors:
            if room.index in d.rooms:
                inward = 0.5
                if d.normal == "x":
                    sign = 1.0 if abs(d.center[0] - room.rect[0]) < 1e-6 else -1.0
                    p = (d.center[0] + sign * inward, d.center[1])
                else:
                    sign = 1.0 if abs(d.center[1] - room.rect[1]) < 1e-6 else -1.0
                    p = (d.center[0], d.center[1] + sign * inward)
                self.seeds.append(self._cell(p))
        rx0, rz0, rx1, rz1 = room.rect
        self.exterior = {
            "-x": abs(rx0 - home[0]) < 1e-6,
            "-z": abs(rz0 - home[1]) < 1e-6,
            "+x": abs(rx1 - home[2]) < 1e-6,
            "+z": abs(rz1 - home[3]) < 1e-6,
        }
        self.objects: list[HomeObject] = []
        self.floor_used = 0.0

    def _cell(self, p: tuple[float, float]) -> tuple[int, int]:
        r = int((p[1] - self.interior[1]) / self.RES)
        c = int((p[0] - self.interior[0]) / self.RES)
        return min(max(r, 0), self.shape[0] - 1), min(max(c, 0), self.shape[1] - 1)

    def _mask(self, rect: Rect) -> tuple[slice, slice]:
        x0, z0 = self.interior[0], self.interior[1]
        r0 = max(0, math.floor((rect[1] - z0) / self.RES))
        r1 = min(self.shape[0], math.ceil((rect[3] - z0) / self.RES))
        c0 = max(0, math.floor((rect[0] - x0) / self.RES))
        c1 = min(self.shape[1], math.ceil((rect[2] - x0) / self.RES))
        return slice(r0, r1), slice(c0, c1)

    def walkable(self, blocked: np.ndarray, objects: list[HomeObject]) -> bool:
        """Doors linked by a corridor `clear_path` wide, and each object within reach of it."""
        padded = np.pad(~blocked, 1, constant_values=False)
        clearance = ndimage.distance_transform_edt(padded)[1:-1, 1:-1] * self.RES
        free = clearance >= self.config.clear_path / 2.0
        labels, _ = ndimage.label(free)
        ids = {int(labels[s]) for s in self.seeds}
        if 0 in ids or len(ids) != 1:
            return False
        component = labels == ids.pop()
        reach = self.config.clear_path / 2.0 + 0.6
        for o in objects:
            if o.placement == ON:
                continue
            x0, z0, x1, z1 = o.footprint()
            if not component[self._mask((x0 - reach, z0 - reach, x1 + reach, z1 + reach))].any():
                return False
        return True

    def try_add(self, obj: HomeObject) -> bool:
        lo, hi = obj.bounds()
        ix0, iz0, ix1, iz1 = self.interior
        if lo[0] < ix0 - 1e-6 or lo[2] < iz0 - 1e-6 or hi[0] > ix1 + 1e-6 or hi[2] > iz1 + 1e-6:
            return False
        if hi[1] > self.config.wall_height + 1e-6 or lo[1] < -1e-6:
            return False
        fp = obj.footprint()
        if any(_rect_overlap(fp, z) for z in self.zones):
            return False
        for other in self.objects:
            if obj.support == other.instance_id:
                continue
            if _overlap((lo, hi), other.bounds(), GAP):
                return False
        if obj.placement == ON:
            self.objects.append(obj)
            return True
        if lo[1] >= AGENT_HEIGHT:  # blocks nothing, but must still be within reach of the corridor
            if not self.walkable(self.blocked, [*self.objects, obj]):
                return False
            self.objects.append(obj)
            return True
        area = (fp[2] - fp[0]) * (fp[3] - fp[1]) if lo[1] < 0.05 else 0.0
        inner = (ix1 - ix0) * (iz1 - iz0)
        if self.floor_used + area > 0.45 * inner:
            return False
        blocked = self.blocked.copy()
        blocked[self._mask(fp)] = True
        if not self.walkable(blocked, [*self.objects, obj]):
            return False
        self.blocked, self.floor_used = blocked, self.floor_used + area
        self.objects.append(obj)
        return True


_SIDES = {"-z": math.pi, "+z": 0.0, "-x": -math.pi / 2, "+x": math.pi / 2}  # yaw facing into the room


def _against_wall(rng: np.random.Generator, state: _Room, size: tuple[float, float, float], exterior: bool, y: float):
    """A centre and yaw with the object's back to one of the room's walls."""
    sides = [s for s in _SIDES if state.exterior[s]] if exterior else list(_SIDES)
    if not sides:
        return None
    side = sides[int(rng.integers(len(sides)))]
    w, _, d = size
    x0, z0, x1, z1 = state.interior
    off = d / 2.0 + 0.01
    if side in ("-z", "+z"):
        if x1 - x0 < w + 0.1:
            return None
        x = rng.uniform(x0 + 0.05 + w / 2, x1 - 0.05 - w / 2)
        z = z0 + off if side == "-z" else z1 - off
    else:
        if z1 - z0 < w + 0.1:
            return None
        z = rng.uniform(z0 + 0.05 + w / 2, z1 - 0.05 - w / 2)
        x = x0 + off if side == "-x" else x1 - off
    return (x, y, z), _SIDES[side]


def _place(
    rng: np.random.Generator, state: _Room, name: str, iid: int, supports: list[HomeObject]
) -> HomeObject | None:
    """Try a few spots for one object of `name`; None if none fits."""
    prior = category_prior(name)
    look = instance_look(name, rng)
    size = look.size
    if prior.full_height:
        size = (size[0], state.config.wall_height, size[2])
    for _ in range(12):
        support = 0
        if prior.placement in (WALL, MOUNTED):
            if prior.placement == MOUNTED:
                y = max(prior.mount_height, size[1] / 2 + 0.02)  # type: ignore[type-var]
                y = min(y, state.config.wall_height - size[1] / 2 - 0.02)
            else:
                y = size[1] / 2
            spot = _against_wall(rng, state, size, prior.exterior, y)
            if spot is None:
                return None
            center, yaw = spot
        elif prior.placement in (FREE, FLAT):
            yaw = float(rng.integers(4)) * math.pi / 2 - math.pi / 2
            ex, ez = (size[2], size[0]) if round(yaw / (math.pi / 2)) % 2 else (size[0], size[2])
            x0, z0, x1, z1 = state.interior
            if x1 - x0 < ex + 0.2 or z1 - z0 < ez + 0.2:
                return None
            center = (
                rng.uniform(x0 + 0.1 + ex / 2, x1 - 0.1 - ex / 2),
                size[1] / 2,
                rng.uniform(z0 + 0.1 + ez / 2, z1 - 0.1 - ez / 2),
            )
        else:
            hosts = [s for s in supports if set(category_prior(s.category).holds) & set(prior.on)]
            if not hosts:
                return None
            host = hosts[int(rng.integers(len(hosts)))]
            (sx0, sz0, sx1, sz1), top = support_surface(host.family, host.size)
            w, h, d = size
            if sx1 - sx0 < w + 0.04 or sz1 - sz0 < d + 0.04:
                continue
            lx, lz = (
                rng.uniform(sx0 + 0.02 + w / 2, sx1 - 0.02 - w / 2),
                rng.uniform(sz0 + 0.02 + d / 2, sz1 - 0.02 - d / 2),
            )
            c, s = quarter_cos_sin(host.yaw)
            bottom = host.center[1] - host.size[1] / 2 + top
            center = (host.center[0] + c * lx + s * lz, bottom + h / 2, host.center[2] - s * lx + c * lz)
            yaw, support = host.yaw, host.instance_id
        obj = HomeObject(
            instance_id=iid,
            category=name,
            room=state.room.index,
            center=(_r(center[0]), _r(center[1]), _r(center[2])),
            size=size,
            yaw=_r(yaw),
            family=look.family,
            color=look.color,
            placement=prior.placement,
            support=support,
        )
        if state.try_add(obj):
            return obj
    return None


_PHASE = {WALL: 0, FREE: 0, FLAT: 1, MOUNTED: 2, ON: 3}


def _furnish(
    rng: np.random.Generator, rooms: list[Room], doors: list[Door], split: str, config: HomeConfig
) -> list[HomeObject]:
    goals = set(goal_categories(split))
    allowed = home_categories(split)
    boost = config.goal_boost if distractor_categories(split) else 1.0
    # train homes: the val_seen names weigh more, as OVON's seen categories are HM3D's common ones
    common = set(goal_categories("val_seen")) if split == "train" else set()
    home = (
        min(r.rect[0] for r in rooms),
        min(r.rect[1] for r in rooms),
        max(r.rect[2] for r in rooms),
        max(r.rect[3] for r in rooms),
    )
    objects: list[HomeObject] = []
    for room in rooms:
        state = _Room(room, doors, rooms, home, config)
        names = [n for n in allowed if category_prior(n).rooms.get(room.type, 0.0) > 0]
        weights = np.array(
            [
                category_prior(n).rooms[room.type]
                * (boost if n in goals else 1.0)
                * (config.train_seen_boost if n in common else 1.0)
                for n in names
            ]
        )
        lo, hi = config.objects_per_room
        target = int(rng.integers(lo, hi + 1))
        if room.type == "hallway":
            target = max(2, target // 2)
        k = min(len(names), 2 * target)
        drawn = list(rng.choice(names, size=k, replace=False, p=weights / weights.sum()))

        def order(n: str) -> tuple[int, float]:
            prior = category_prior(n)
            return _PHASE[prior.placement], -prior.real_size[0] * prior.real_size[2]

        # The first `target` draws are the room's intended contents, big furniture first so that
        # supports exist before what stands on them; later draws only stand in for failures.
        drawn = sorted(drawn[:target], key=order) + sorted(drawn[target:], key=order)
        placed = 0
        for name in drawn:
            if placed >= target:
                break
            obj = _place(rng, state, str(name), len(objects) + 1, state.objects)
            if obj is not None:
                objects.append(obj)
                placed += 1
    return objects


def _check_config(config: HomeConfig) -> None:
    if not 2 <= config.min_rooms <= config.max_rooms <= 12:
        raise ValueError(f"HomeConfig rooms {config.min_rooms}-{config.max_rooms}: expected 2 <= min <= max <= 12")
    lo, hi = config.objects_per_room
    if not 0 <= lo <= hi:
        raise ValueError(f"HomeConfig.objects_per_room {config.objects_per_room}: expected 0 <= low <= high")
    if not 0.0 < config.door_width <= config.min_room_side - 0.6:
        raise ValueError(f"HomeConfig.door_width {config.door_width}: expected (0, min_room_side - 0.6]")
    if not 2.0 <= config.door_height < config.wall_height:
        raise ValueError(f"HomeConfig.door_height {config.door_height}: expected 2.0 <= it < wall_height")


def generate_home(scene_id: str, split: str, seed: int, config: HomeConfig | None = None) -> HomeSpec:
    """One home, fully determined by (scene_id, split, seed, config)."""
    if not isinstance(scene_id, str) or not scene_id:
        raise ValueError(f"scene_id is {scene_id!r}; expected a non-empty string")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"seed is {seed!r}; expected an integer")
    config = config or HomeConfig()
    goals = set(goal_categories(split))  # raises on an unknown split
    _check_config(config)
    rng = _rng(scene_id, split, seed)
    wall_color = _WALL_COLORS[int(rng.integers(len(_WALL_COLORS)))]
    need = config.min_goal_categories if distractor_categories(split) else 0
    for _ in range(20):
        rooms, doors = _layout(rng, config)
        objects = _furnish(rng, rooms, doors, split, config)
        if len({o.category for o in objects} & goals) >= need:
            return HomeSpec(
                scene_id=scene_id,
                split=split,
                seed=int(seed),
                wall_height=_r(config.wall_height),
                wall_thickness=_r(config.wall_thickness),
                wall_color=wall_color,
                ceiling_color=(245, 245, 240),
                rooms=rooms,
                doors=doors,
                objects=objects,
            )
    raise RuntimeError(f"home {scene_id!r} ({split}): could not place {need} goal categories in 20 layouts")
