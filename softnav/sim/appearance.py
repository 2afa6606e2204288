"""What each object looks like: family, colour and size from `data/appearance.json`.

The JSON is built once, offline, by `scripts/build_appearance.py` from the meaning of each name
(MiniLM embeddings), and committed; the simulator reads only the JSON, so homes never depend on
a model's float noise and `sim` never imports torch. Per-instance variation (a slightly larger
sofa, a slightly bluer chair) comes from the home's seeded RNG.

Shape proportions shared by the mesh builder and the furniture placer (where things can be put
on a sofa's seat, say) live here too, so the two never disagree.
"""

from __future__ import annotations

import colorsys
import json
import math
from dataclasses import dataclass
from functools import cache
from importlib import resources

import numpy as np

# Shape proportions (fractions of an object's box), used by mesh.py and support_surface().
SEAT_HEIGHT = 0.5  # seat top of the chair and sofa families, fraction of height
CHAIR_BACK = 0.12  # chair backrest depth, fraction of depth (at the back, local +z)
SOFA_BACK = 0.25  # sofa backrest depth
BED_HEAD = 0.06  # bed headboard depth
SIZE_JITTER = 0.10  # per-instance size varies by up to +-10 % per axis
HUE_JITTER, SV_JITTER = 0.02, 0.06  # per-instance colour variation in HSV


@dataclass(frozen=True)
class Look:
    """How one object (or a category's typical object) looks."""

    family: str
    color: tuple[int, int, int]  # albedo, sRGB 0-255
    size: tuple[float, float, float]  # box in the object's frame: width x, height y, depth z (metres)


@cache
def _data() -> dict:
    text = resources.files("softnav").joinpath("data/appearance.json").read_text(encoding="utf-8")
    data = json.loads(text)
    for key in ("families", "categories", "cosine"):
        if key not in data:
            raise RuntimeError(
                f"softnav/data/appearance.json lacks {key!r}; rebuild it with scripts/build_appearance.py"
            )
    return data


def families() -> tuple[str, ...]:
    """The shape families, in the JSON's order."""
    return tuple(_data()["families"])


def category_look(name: str) -> Look:
    """A category's base look (no per-instance variation)."""
    cats = _data()["categories"]
    if name not in cats:
        raise KeyError(f"no appearance for category {name!r}; expected one of the {len(cats)} in appearance.json")
    entry = cats[name]
    return Look(entry["family"], tuple(entry["color"]), tuple(float(v) for v in entry["size"]))  # type: ignore[arg-type]


def instance_look(name: str, rng: np.random.Generator) -> Look:
    """One instance's look: the category's, with seeded size and colour jitter."""
    base = category_look(name)
    scale = 1.0 + rng.uniform(-SIZE_JITTER, SIZE_JITTER, size=3)
    size = tuple(round(float(v * s), 3) for v, s in zip(base.size, scale, strict=True))
    h, s, v = colorsys.rgb_to_hsv(*(c / 255.0 for c in base.color))
    h = (h + rng.uniform(-HUE_JITTER, HUE_JITTER)) % 1.0
    s = min(1.0, max(0.0, s + rng.uniform(-SV_JITTER, SV_JITTER)))
    v = min(1.0, max(0.0, v + rng.uniform(-SV_JITTER, SV_JITTER)))
    color = tuple(round(255 * c) for c in colorsys.hsv_to_rgb(h, s, v))
    return Look(base.family, color, size)  # type: ignore[arg-type]


def appearance_distance(a: str, b: str) -> float:
    """How different two categories look: 1 for another family, plus colour and size differences.

    Colour counts as RGB distance over the largest possible one, size as the mean absolute log
    ratio per axis; both are in [0, ~1], so a shared family dominates.
    """
    la, lb = category_look(a), category_look(b)
    family = 0.0 if la.family == lb.family else 1.0
    colour = float(np.linalg.norm(np.subtract(la.color, lb.color))) / (255.0 * math.sqrt(3.0))
    size = float(np.mean(np.abs(np.log(np.divide(la.size, lb.size)))))
    return family + colour + 0.25 * size


def name_cosine(a: str, b: str) -> float:
    """The MiniLM cosine of two category names, as recorded when the JSON was built."""
    cos = _data()["cosine"]
    names = cos["names"]
    for n in (a, b):
        if n not in names:
            raise KeyError(f"no embedding cosine for category {n!r}")
    return float(cos["matrix"][names.index(a)][names.index(b)])


def support_surface(family: str, size: tuple[float, float, float]) -> tuple[tuple[float, float, float, float], float]:
    """The usable top of a support in its own frame: (x0, z0, x1, z1) about its centre, and the
    height of that top above the object's bottom. Backs and headboards sit at local +z."""
    w, h, d = size
    if family == "chair":
        return (-w / 2, -d / 2, w / 2, d / 2 - CHAIR_BACK * d), SEAT_HEIGHT * h
    if family == "sofa":
        arm = 0.12 * w
        return (-w / 2 + arm, -d / 2, w / 2 - arm, d / 2 - SOFA_BACK * d), SEAT_HEIGHT * h
    if family == "bed":
        return (-w / 2, -d / 2, w / 2, d / 2 - BED_HEAD * d), 0.8 * h
    return (-w / 2, -d / 2, w / 2, d / 2), h
