"""Description goals from the home itself: "the blue armchair next to the bed in the bedroom".

GOAT-Bench's `lang_desc` and SG3D's step sentences name one instance by what can be seen of it
and around it. Here a description is four attributes read from the home's spec: the instance's
category, its colour name (the nearest of a small palette to its albedo), the type of its room,
and the category of the nearest other object of that room (within `near` metres, box to box).
An instance *fits* a description when its category, colour and room type agree and an object of
the named category lies within `near` of it; a description is kept only when exactly one
instance of the home fits it, so that it names one instance and no other (else the instance gets
no description and is never a description goal).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from softnav.sim.homes import HomeObject, HomeSpec

# Reference albedos of the colour names (sRGB); an object is named for the nearest one.
_PALETTE = {
    "black": (30, 30, 30),
    "grey": (128, 128, 128),
    "white": (235, 235, 235),
    "red": (190, 40, 40),
    "orange": (225, 130, 40),
    "yellow": (225, 205, 60),
    "green": (60, 150, 70),
    "blue": (50, 90, 190),
    "purple": (130, 70, 160),
    "pink": (225, 140, 170),
    "brown": (120, 80, 45),
    "beige": (215, 195, 160),
}
_NAMES = tuple(_PALETTE)
_REFS = np.asarray([_PALETTE[n] for n in _NAMES], dtype=np.float64)
NEAR = 1.5  # metres, box to box: how close "next to" is


@dataclass(frozen=True)
class Description:
    """The attributes a description states."""

    category: str
    color: str
    room: str
    neighbour: str

    def text(self) -> str:
        name, neighbour, room = _spoken(self.category), _spoken(self.neighbour), _spoken(self.room)
        return f"the {self.color} {name} next to the {neighbour} in the {room}"


def _spoken(name: str) -> str:
    return name.replace("_", " ")


def color_name(rgb: tuple[int, int, int]) -> str:
    """The palette's name nearest to an sRGB albedo."""
    return _NAMES[int(np.argmin(np.linalg.norm(_REFS - np.asarray(rgb, dtype=np.float64), axis=1)))]


def box_gap(a: HomeObject, b: HomeObject) -> float:
    """Metres between two objects' boxes in the floor plane (0 when they touch or overlap)."""
    (alo, ahi), (blo, bhi) = a.bounds(), b.bounds()
    gap = np.maximum(np.maximum(blo - ahi, alo - bhi), 0.0)[[0, 2]]
    return float(np.hypot(*gap))


def _neighbours(spec: HomeSpec, obj: HomeObject, near: float) -> list[tuple[float, HomeObject]]:
    """The other objects of its room within `near`, nearest first (ties by instance id)."""
    found = [
        (box_gap(obj, other), other)
        for other in spec.objects
        if other.instance_id != obj.instance_id and other.room == obj.room and other.category != obj.category
    ]
    return sorted(((d, o) for d, o in found if d <= near), key=lambda item: (item[0], item[1].instance_id))


def fits(spec: HomeSpec, obj: HomeObject, description: Description, near: float = NEAR) -> bool:
    """Whether `obj` is one the description could mean."""
    return (
        obj.category == description.category
        and color_name(obj.color) == description.color
        and spec.rooms[obj.room].type == description.room
        and any(other.category == description.neighbour for _, other in _neighbours(spec, obj, near))
    )


def describe(spec: HomeSpec, obj: HomeObject, near: float = NEAR) -> Description | None:
    """The description of `obj` (its nearest neighbour named), or None when it has no neighbour
    near enough or the description also fits another instance of the home."""
    neighbours = _neighbours(spec, obj, near)
    if not neighbours:
        return None
    description = Description(obj.category, color_name(obj.color), spec.rooms[obj.room].type, neighbours[0][1].category)
    matches = [o.instance_id for o in spec.objects if fits(spec, o, description, near)]
    return description if matches == [obj.instance_id] else None


def describe_home(spec: HomeSpec, near: float = NEAR) -> dict[int, Description]:
    """Every instance of the home that has an unambiguous description, by instance id."""
    out = {}
    for obj in spec.objects:
        description = describe(spec, obj, near)
        if description is not None:
            out[obj.instance_id] = description
    return out
