"""The tiny preset's base-LM corpus: coordinates, spatial arithmetic and home knowledge, as text.

The paper freezes a pretrained VLM; the tiny preset pretrains its own few-million-parameter LM
on this corpus so that SFT starts from a model that already reads and writes coordinates. It is
privileged, offline data (it reads `HomeSpec`s), built from ``train`` homes only: an evaluation
home, or any text of the navigation decision task itself (instruction + entities + "go to"), is
never in it. Coordinates are episode-frame ones written by `format_coordinate` ("0.5, 3.2":
x to the right, y forward, metres); headings follow the prompt's convention (degrees, 0 = start
heading, positive = left). Every coordinate that answers something ends with the delimiter
token, as an SFT answer does. What each template teaches:

- ``ahead``: "From 1.0, 2.0 heading 0 degrees, 3.0 m ahead is 1.0, 5.0<d>" (also behind, left,
  right): heading arithmetic and the sign conventions of the frame.
- ``offset``: "1.0, 2.0 plus 0.5 right and 3.0 forward is 1.5, 5.0<d>": the axes themselves.
- ``distance``: "The distance from 1.0, 2.0 to 4.0, 6.0 is 5.0 m.": metric distance.
- ``nearer``: "From 0.5, 1.0 the nearer of 2.0, 3.0 and -4.0, 1.5 is 2.0, 3.0<d>": comparing
  distances, which the frontier choice needs.
- ``direction``: "From 0.0, 0.0 heading 90 degrees, 1.0, 1.0 is ahead-right, 1.4 m away.": the
  egocentric words of the rich-text interface (`policy.prompts.direction_word`).
- ``rooms``: "The toilet is in the bathroom." and "A kitchen has a stove, a sink and a fridge.",
  from the object placements of the train homes: which rooms hold which things.
- ``layout``: a described home seen from one start pose: "In this home the bed is at 3.1, -0.4<d>",
  which room each object is in, and questions answered from the passage ("The nearest chair to
  1.0, 2.0 is at ...<d>"): grounding names in coordinates within one context.

Everything is drawn from one RNG seeded by `seed`; the same homes and seed give the same texts.
"""

from __future__ import annotations

import math
from collections import Counter, defaultdict
from collections.abc import Sequence

import numpy as np

from softnav.geometry import EpisodeFrame, format_coordinate
from softnav.policy.prompts import direction_word
from softnav.sim.homes import HomeSpec
from softnav.types import Pose

DELIMITER = "<|coord_end|>"
_HEADINGS = (0, 90, 180, -90, 45, -45, 135, -135)
_CANONICAL = EpisodeFrame((0.0, 0.0, 0.0), 0.0)


def _name(text: str) -> str:
    return text.replace("_", " ")


def _article(word: str) -> str:
    return "an" if word[:1].lower() in "aeiou" else "a"


def _listing(items: Sequence[str]) -> str:
    if len(items) == 1:
        return items[0]
    return ", ".join(items[:-1]) + " and " + items[-1]


def _round1(value: float) -> float:
    """To one decimal, as `format_coordinate` shows it (so arithmetic on shown numbers is exact)."""
    return float(f"{value:.1f}")


def _coord(xy: np.ndarray) -> str:
    return format_coordinate(float(xy[0]), float(xy[1]))


class _Writer:
    """The templates (see the module docstring); one RNG drives every choice."""

    def __init__(self, rng: np.random.Generator, delimiter: str) -> None:
        self.rng = rng
        self.d = delimiter

    def point(self, scale: float = 8.0) -> np.ndarray:
        return np.array([_round1(v) for v in self.rng.uniform(-scale, scale, 2)])

    def heading(self) -> int:
        # Quarter turns most of the time: they are the turns the agent's start headings take.
        return int(_HEADINGS[int(self.rng.integers(4 if self.rng.random() < 0.7 else len(_HEADINGS)))])

    @staticmethod
    def ahead_vector(heading_deg: float) -> np.ndarray:
        h = math.radians(heading_deg)
        return np.array([-math.sin(h), math.cos(h)])

    def ahead(self) -> str:
        p, h = self.point(), self.heading()
        dist = _round1(float(self.rng.uniform(0.5, 6.0)))
        word, turn = [("ahead", 0), ("behind", 180), ("to the left", 90), ("to the right", -90)][
            int(self.rng.integers(4))
        ]
        q = p + dist * self.ahead_vector(h + turn)
        return f"From {_coord(p)} heading {h} degrees, {dist:.1f} m {word} is {_coord(q)}{self.d}"

    def offset(self) -> str:
        p = self.point()
        dx, dy = (_round1(v) for v in self.rng.uniform(-4.0, 4.0, 2))
        side = f"{abs(dx):.1f} {'right' if dx >= 0 else 'left'}"
        along = f"{abs(dy):.1f} {'forward' if dy >= 0 else 'back'}"
        return f"{_coord(p)} plus {side} and {along} is {_coord(p + np.array([dx, dy]))}{self.d}"

    def distance(self) -> str:
        a, b = self.point(), self.point()
        return f"The distance from {_coord(a)} to {_coord(b)} is {float(np.linalg.norm(a - b)):.1f} m."

    def nearer(self) -> str:
        p = self.point()
        while True:
            a, b = self.point(), self.point()
            da, db = float(np.linalg.norm(a - p)), float(np.linalg.norm(b - p))
            if abs(da - db) > 0.3:
                break
        near = a if da < db else b
        return f"From {_coord(p)} the nearer of {_coord(a)} and {_coord(b)} is {_coord(near)}{self.d}"

    def direction(self) -> str:
        p, h = self.point(), self.heading()
        q = p + self.rng.uniform(-5.0, 5.0, 2)
        q = np.array([_round1(v) for v in q])
        if np.allclose(p, q):
            q = q + np.array([0.0, 1.0])
        agent = Pose(tuple(_CANONICAL.to_world(p)), math.radians(h))  # type: ignore[arg-type]
        word = direction_word(agent, _CANONICAL.to_world(q))
        return (
            f"From {_coord(p)} heading {h} degrees, {_coord(q)} is {word}, {float(np.linalg.norm(q - p)):.1f} m away."
        )

    def arithmetic(self, n: int) -> list[str]:
        kinds = (self.ahead, self.offset, self.distance, self.nearer, self.direction)
        return [kinds[int(self.rng.integers(len(kinds)))]() for _ in range(n)]

    def rooms(self, home: HomeSpec) -> str:
        room_type = {r.index: _name(r.type) for r in home.rooms}
        lines = []
        for category, room in sorted({(o.category, room_type[o.room]) for o in home.objects}):
            lines.append(f"The {_name(category)} is in the {room}.")
        contents: dict[str, Counter[str]] = defaultdict(Counter)
        for o in home.objects:
            contents[room_type[o.room]][_name(o.category)] += 1
        for room, things in sorted(contents.items()):
            names = [f"{_article(n)} {n}" for n, _ in things.most_common(5)]
            lines.append(f"{_article(room).capitalize()} {room} has {_listing(names)}.")
        order = self.rng.permutation(len(lines))
        return "\n".join(lines[i] for i in order)

    def layout(self, home: HomeSpec, n_questions: int) -> str:
        room = home.rooms[int(self.rng.integers(len(home.rooms)))]
        x0, z0, x1, z1 = room.interior(home.wall_thickness)
        start = (float(self.rng.uniform(x0 + 0.3, x1 - 0.3)), 0.0, float(self.rng.uniform(z0 + 0.3, z1 - 0.3)))
        frame = EpisodeFrame(start, float(self.rng.integers(4)) * math.pi / 2.0)
        room_type = {r.index: _name(r.type) for r in home.rooms}
        objects = [o for o in home.objects if o.support == 0] or list(home.objects)
        xy = {o.instance_id: np.array([_round1(v) for v in frame.to_episode(np.asarray(o.center))]) for o in objects}
        start_room = _name(room.type)
        lines = [
            f"This home has {len(home.rooms)} rooms. You start at 0.0, 0.0 heading 0 degrees, in the {start_room}."
        ]
        for i in self.rng.permutation(len(objects)):
            o = objects[int(i)]
            lines.append(f"In this home the {_name(o.category)} is at {_coord(xy[o.instance_id])}{self.d}")
            if self.rng.random() < 0.4:
                lines.append(f"The {_name(o.category)} at {_coord(xy[o.instance_id])} is in the {room_type[o.room]}.")
        for _ in range(n_questions):
            category = objects[int(self.rng.integers(len(objects)))].category
            same = [o for o in objects if o.category == category]
            p = self.point(4.0)
            best = min(same, key=lambda o: float(np.linalg.norm(xy[o.instance_id] - p)))
            lines.append(f"The nearest {_name(category)} to {_coord(p)} is at {_coord(xy[best.instance_id])}{self.d}")
        return "\n".join(lines)


def build_corpus(
    homes: Sequence[HomeSpec],
    *,
    seed: int,
    arithmetic: int = 6000,
    layouts: int = 4,
    questions_per_layout: int = 12,
    rooms: int = 1,
    delimiter: str = DELIMITER,
) -> list[str]:
    """Documents of the base-LM corpus from train homes (templates in the module docstring)."""
    if not homes:
        raise ValueError("build_corpus needs at least one train home")
    others = sorted({h.split for h in homes if h.split != "train"})
    if others:
        raise ValueError(
            f"build_corpus takes train homes only, got homes of split(s) {others}: evaluation homes never enter it"
        )
    for name, value in (
        ("arithmetic", arithmetic),
        ("layouts", layouts),
        ("questions_per_layout", questions_per_layout),
        ("rooms", rooms),
    ):
        if value < 0:
            raise ValueError(f"{name} must be >= 0, got {value}")
    writer = _Writer(np.random.default_rng([seed, 7]), delimiter)
    docs: list[str] = []
    block = 8  # arithmetic sentences per document
    sentences = writer.arithmetic(arithmetic)
    docs.extend("\n".join(sentences[i : i + block]) for i in range(0, len(sentences), block))
    for home in homes:
        if not home.objects:
            continue
        docs.extend(writer.rooms(home) for _ in range(rooms))
        docs.extend(writer.layout(home, questions_per_layout) for _ in range(layouts))
    order = np.random.default_rng([seed, 11]).permutation(len(docs))
    return [docs[i] for i in order]
