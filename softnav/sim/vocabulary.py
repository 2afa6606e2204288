"""The embedded benchmark's vocabulary: OVON's evaluation category names, the training-only names,
and where each lives.

Evaluation goals come from OVON's own evaluation lists (`data/ovon_eval_categories.json`,
docs/architecture.md §6). Training homes hold the val_seen names and some three hundred further
household names (`data/train_categories.txt`), as OVON's training episodes span many more
categories than its val_seen split; none of them is an evaluation-only name or a near-duplicate of
one (`near_duplicate_reasons`). The room priors are curated by hand as readable tables, because a
home is only a useful test of object search if things sit where a person would look for them: the
stove in the kitchen, the toilet in the bathroom, the lamp on a table.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from functools import cache
from importlib import resources

ROOM_TYPES = ("bedroom", "bathroom", "kitchen", "living_room", "dining_room", "office", "hallway")

# Placements. WALL: floor-standing with its back to a wall; FREE: free-standing on the floor;
# MOUNTED: hung on a wall with its centre at a height; FLAT: flat on the floor (a rug);
# ON: on top of a support furniture.
WALL, FREE, MOUNTED, FLAT, ON = "wall", "free", "mounted", "flat", "on"
PLACEMENTS = (WALL, FREE, MOUNTED, FLAT, ON)

# Support tags: what the top of a support furniture can carry.
SUPPORT_TAGS = ("surface", "table", "desk", "seat", "bed")

# The near-duplicate rule for training-only names. A name may not furnish a train home when, against
# any evaluation-only name (val_seen_synonyms or val_unseen): its all-MiniLM-L6-v2 cosine (the text
# encoder's own space) is at least NEAR_DUPLICATE_COSINE; one name's words (plurals folded) contain
# the other's ("floor lamp" and "lamp", "chest" and "chest drawer"); or EVAL_SYNONYMS lists it, for
# synonyms MiniLM places far apart (nightstand and bedside table: 0.68; rug and mat: 0.48). 0.70 is
# below the cosine of every paraphrase checked (office chair ~ desk chair 0.90, cupboard ~ kitchen
# cabinet 0.76, potted plant ~ plant 0.72) and near that of OVON's own seen/synonym pairs, which OVON
# counts as distinct categories (chair ~ armchair 0.73).
NEAR_DUPLICATE_COSINE = 0.70
EVAL_SYNONYMS: dict[str, str] = {
    "area rug": "rug", "banister": "handrail", "bed frame": "bedframe", "bedside table": "nightstand",
    "bike": "bicycle", "bureau": "dresser", "coat hanger": "hanger", "coffee maker": "coffee machine",
    "couch table": "coffee table", "doormat": "rug", "drape": "curtain", "drapes": "curtain",
    "duvet": "bed sheet", "footstool": "ottoman", "fridge": "refrigerator", "hassock": "ottoman",
    "houseplant": "plant", "mat": "rug", "night table": "nightstand", "photograph": "photo",
    "pouf": "ottoman", "rug pad": "rug", "sculpture": "statue", "shades": "blinds", "staircase": "stair",
    "stairs": "stair", "tumbler": "glass",
}  # fmt: skip

_ROOM_ALIASES = {
    "bed": "bedroom",
    "bath": "bathroom",
    "kit": "kitchen",
    "liv": "living_room",
    "din": "dining_room",
    "off": "office",
    "hall": "hallway",
}

# One row per category. rooms: room (alias) and weight; size: real-life width (along the wall),
# depth and height in metres; extra: `at=H` centre height of a mounted object (`at=ceiling` spans
# floor to ceiling), `on=TAGS` what it may stand on, `holds=TAGS` what its top carries, `ext`
# only on an exterior wall.
_TABLE = """
# name                 | rooms                                  | place   | w    d    h    | extra
basket                 | bath 1 bed 1 kit 1 liv 1               | free    | 0.40 0.30 0.30 |
bath towel             | bath 5                                 | mounted | 0.60 0.05 0.80 | at=1.20
bathroom cabinet       | bath 5                                 | wall    | 0.60 0.35 0.80 | holds=surface
bathtub                | bath 4                                 | wall    | 1.60 0.75 0.55 |
bed                    | bed 6                                  | wall    | 1.60 2.00 0.55 | holds=bed
bench                  | hall 3 liv 1 din 1 bed 1               | wall    | 1.20 0.40 0.45 | holds=seat
blanket                | bed 3 liv 1                            | on      | 0.90 0.70 0.06 | on=bed,seat
board                  | off 3 kit 1 hall 1                     | mounted | 0.90 0.03 0.60 | at=1.50
box                    | off 2 hall 2 bed 1 liv 1               | free    | 0.45 0.35 0.30 |
cabinet                | kit 2 liv 2 off 2 din 1 hall 1 bed 1   | wall    | 0.80 0.45 0.90 | holds=surface
case                   | bed 2 hall 2 off 1                     | free    | 0.50 0.25 0.70 |
chair                  | din 3 off 2 liv 2 bed 1 kit 1          | free    | 0.45 0.50 0.90 |
cloth                  | bath 2 kit 2 bed 1                     | on      | 0.40 0.30 0.03 | on=surface
clothes                | bed 4 bath 1                           | on      | 0.50 0.40 0.12 | on=bed,seat,surface
clothes dryer          | bath 2 kit 1 hall 1                    | wall    | 0.60 0.60 0.85 |
container              | kit 3 off 1 bath 1                     | on      | 0.25 0.25 0.25 | on=surface
couch                  | liv 6 off 1                            | wall    | 2.00 0.90 0.85 | holds=seat
desk                   | off 6 bed 2                            | wall    | 1.20 0.60 0.75 | holds=surface,desk
drawer                 | bed 3 off 2 liv 1                      | wall    | 0.60 0.45 0.70 | holds=surface
fire extinguisher      | kit 3 hall 3 off 1                     | wall    | 0.18 0.18 0.55 |
handbag                | bed 2 hall 2 liv 1                     | on      | 0.35 0.15 0.28 | on=surface,seat
heater                 | liv 2 bed 2 bath 1 off 1               | wall    | 0.80 0.12 0.60 |
kitchen lower cabinet  | kit 6                                  | wall    | 1.20 0.60 0.90 | holds=surface
monitor                | off 5 bed 1                            | on      | 0.55 0.20 0.40 | on=desk
oven                   | kit 6                                  | wall    | 0.60 0.60 0.90 |
oven and stove         | kit 5                                  | wall    | 0.75 0.65 0.95 |
rack                   | kit 1 bath 1 hall 2 off 1              | wall    | 0.80 0.35 1.40 |
shower cabin           | bath 5                                 | wall    | 0.90 0.90 2.00 |
sideboard              | din 4 liv 3                            | wall    | 1.60 0.45 0.80 | holds=surface
sink                   | bath 4 kit 3                           | wall    | 0.60 0.45 0.85 |
sink cabinet           | bath 4 kit 2                           | wall    | 0.80 0.50 0.85 | holds=surface
stool                  | kit 3 bath 1 off 1 liv 1               | free    | 0.35 0.35 0.65 |
storage shelving       | off 2 hall 2 kit 1 liv 1               | wall    | 1.00 0.40 1.80 |
stove                  | kit 6                                  | wall    | 0.60 0.60 0.90 |
support beam           | liv 2 hall 2 din 1 kit 1               | free    | 0.25 0.25 2.60 | at=ceiling
table                  | din 4 liv 2 kit 2 off 1                | free    | 1.20 0.80 0.75 | holds=surface,table,desk
toilet                 | bath 6                                 | wall    | 0.40 0.70 0.80 |
towel                  | bath 5 kit 1                           | mounted | 0.45 0.05 0.60 | at=1.10
tv                     | liv 5 bed 2                            | mounted | 1.10 0.08 0.65 | at=1.30
wardrobe               | bed 6 hall 1                           | wall    | 1.20 0.60 2.00 |
washing machine        | bath 3 kit 2 hall 1                    | wall    | 0.60 0.60 0.85 |
window                 | bed 2 liv 2 kit 2 din 2 off 2 bath 1   | mounted | 1.00 0.08 1.20 | at=1.45 ext
armchair               | liv 4 bed 1 off 1                      | free    | 0.85 0.85 0.90 | holds=seat
backpack               | bed 2 hall 2 off 2                     | free    | 0.32 0.22 0.45 |
bath cabinet           | bath 5                                 | wall    | 0.60 0.35 0.85 | holds=surface
bathroom counter       | bath 4                                 | wall    | 1.20 0.55 0.85 | holds=surface
bed sheet              | bed 4                                  | on      | 1.40 1.20 0.04 | on=bed
bedside lamp           | bed 5                                  | on      | 0.25 0.25 0.45 | on=surface
bicycle                | hall 4 liv 1                           | wall    | 1.70 0.50 1.00 |
chest drawer           | bed 4 hall 1 liv 1                     | wall    | 0.80 0.45 0.90 | holds=surface
chest of drawers       | bed 4 hall 1                           | wall    | 0.90 0.50 1.00 | holds=surface
clothes rack           | bed 3 hall 2 bath 1                    | free    | 1.20 0.50 1.60 |
coffee table           | liv 5                                  | free    | 1.10 0.60 0.45 | holds=surface,table
computer desk          | off 5 bed 2                            | wall    | 1.30 0.65 0.75 | holds=surface,desk
curtain                | liv 2 bed 2 din 1 off 1                | mounted | 1.20 0.06 2.20 | at=1.22 ext
curtain rod            | liv 2 bed 2 din 1                      | mounted | 1.60 0.06 0.05 | at=2.30 ext
cushion                | liv 5 bed 1                            | on      | 0.45 0.45 0.15 | on=seat,bed
desk chair             | off 5 bed 1                            | free    | 0.60 0.60 1.00 |
dining chair           | din 5 kit 2                            | free    | 0.45 0.50 0.95 |
dining table           | din 6 kit 2                            | free    | 1.60 0.90 0.75 | holds=surface,table
electric box           | hall 4 kit 1                           | mounted | 0.40 0.12 0.50 | at=1.60
exercise equipment     | liv 1 off 2 bed 1                      | free    | 1.50 0.70 1.20 |
fireplace              | liv 4 din 1                            | wall    | 1.40 0.50 1.10 | holds=surface
furnace                | hall 2 kit 1                           | wall    | 0.60 0.70 1.50 |
kitchen cabinet        | kit 6                                  | wall    | 1.00 0.60 0.90 | holds=surface
kitchen counter        | kit 6                                  | wall    | 1.80 0.65 0.92 | holds=surface
kitchen island         | kit 4                                  | free    | 1.80 0.90 0.92 | holds=surface
lamp                   | liv 3 bed 2 off 2                      | free    | 0.40 0.40 1.60 |
lamp table             | liv 3 bed 2                            | wall    | 0.50 0.50 0.60 | holds=surface
railing                | hall 4 liv 1                           | wall    | 1.80 0.08 0.95 |
refrigerator cabinet   | kit 5                                  | wall    | 0.80 0.65 2.00 |
shelf                  | liv 2 off 3 bed 1 kit 1                | wall    | 0.90 0.35 1.80 |
shower curtain         | bath 5                                 | mounted | 1.20 0.05 1.80 | at=1.20
stairs railing         | hall 5                                 | wall    | 2.00 0.08 0.95 |
table lamp             | liv 3 bed 2 off 2                      | on      | 0.30 0.30 0.50 | on=surface
tablecloth             | din 4 kit 2                            | on      | 1.00 0.70 0.03 | on=table
throw blanket          | liv 4 bed 2                            | on      | 0.80 0.60 0.06 | on=seat,bed
tv stand               | liv 5 bed 1                            | wall    | 1.40 0.45 0.50 | holds=surface
window curtain         | liv 2 bed 2 din 1 off 1                | mounted | 1.00 0.06 1.60 | at=1.50 ext
window frame           | bed 2 liv 2 kit 2 din 2 off 2 bath 1   | mounted | 1.10 0.10 1.30 | at=1.45 ext
bedframe               | bed 6                                  | wall    | 1.60 2.10 0.45 | holds=bed
blinds                 | bed 2 off 2 liv 1 kit 1                | mounted | 1.00 0.05 1.20 | at=1.50 ext
book                   | off 3 liv 2 bed 2                      | on      | 0.24 0.17 0.04 | on=surface
carpet                 | liv 4 bed 2 off 1 hall 1               | flat    | 2.00 1.50 0.02 |
clothes hanger rod     | bed 3 hall 1                           | mounted | 1.20 0.05 0.05 | at=1.70
coffee machine         | kit 5                                  | on      | 0.25 0.35 0.35 | on=surface
dishwasher             | kit 5                                  | wall    | 0.60 0.60 0.85 |
dresser                | bed 5                                  | wall    | 1.20 0.50 0.85 | holds=surface
exercise bike          | liv 1 off 2 bed 1                      | free    | 0.60 1.10 1.20 |
flower vase            | liv 3 din 3                            | on      | 0.18 0.18 0.35 | on=surface
flowerpot              | liv 3 kit 1 hall 1                     | free    | 0.35 0.35 0.40 |
freezer                | kit 4                                  | wall    | 0.60 0.65 1.50 |
glass                  | kit 3 din 3                            | on      | 0.08 0.08 0.12 | on=surface
guitar                 | liv 3 bed 2 off 1                      | wall    | 0.40 0.12 1.00 |
handrail               | hall 4 bath 1                          | mounted | 1.50 0.08 0.08 | at=0.90
hanger                 | bed 3 hall 2                           | mounted | 0.40 0.05 0.25 | at=1.60
hanging clothes        | bed 4 hall 1                           | mounted | 0.50 0.15 0.90 | at=1.30
island                 | kit 5                                  | free    | 1.60 0.90 0.92 | holds=surface
microwave              | kit 5                                  | on      | 0.50 0.38 0.30 | on=surface
mirror                 | bath 4 bed 2 hall 2                    | mounted | 0.60 0.03 0.90 | at=1.45
nightstand             | bed 6                                  | wall    | 0.50 0.40 0.55 | holds=surface
ottoman                | liv 4 bed 1                            | free    | 0.60 0.60 0.45 | holds=seat
photo                  | liv 2 bed 2 off 1 hall 1               | on      | 0.20 0.05 0.25 | on=surface
picture                | liv 4 bed 2 din 2 hall 2 off 1         | mounted | 0.80 0.03 0.60 | at=1.50
pillow                 | bed 5 liv 1                            | on      | 0.60 0.40 0.15 | on=bed,seat
plant                  | liv 4 off 2 hall 1 din 1 kit 1         | free    | 0.50 0.50 1.10 |
printer                | off 5                                  | on      | 0.45 0.40 0.25 | on=desk,surface
refrigerator           | kit 6                                  | wall    | 0.80 0.70 1.80 |
rug                    | liv 3 bed 3 din 2 hall 2 bath 1        | flat    | 1.60 1.00 0.02 |
shower glass           | bath 5                                 | wall    | 1.00 0.05 1.90 |
stair                  | hall 5 liv 1                           | wall    | 0.90 2.00 1.60 |
statue                 | liv 3 hall 2 off 1                     | free    | 0.40 0.40 0.90 |
vase                   | liv 3 din 2 hall 1                     | on      | 0.20 0.20 0.40 | on=surface
"""


@dataclass(frozen=True)
class CategoryPrior:
    """Where a category lives in a home and how it is placed there."""

    name: str
    rooms: dict[str, float]  # room type -> relative weight
    placement: str  # one of PLACEMENTS
    real_size: tuple[float, float, float]  # real-life (width x, height y, depth z), metres
    mount_height: float | None = None  # centre height of a MOUNTED object; None = not mounted
    full_height: bool = False  # spans floor to ceiling (a support beam)
    on: tuple[str, ...] = ()  # support tags it may stand on (placement ON)
    holds: tuple[str, ...] = ()  # support tags its top offers
    exterior: bool = False  # only on an exterior wall (windows and their curtains)


def _parse_row(line: str) -> CategoryPrior:
    cells = [c.strip() for c in line.split("|")]
    if len(cells) != 5:
        raise ValueError(f"vocabulary table row has {len(cells)} cells, expected 5: {line!r}")
    name, rooms_text, placement, size_text, extra = cells
    words = rooms_text.split()
    rooms = {_ROOM_ALIASES[words[i]]: float(words[i + 1]) for i in range(0, len(words), 2)}
    w, d, h = (float(v) for v in size_text.split())
    fields: dict = {"mount_height": None, "full_height": False, "on": (), "holds": (), "exterior": False}
    for token in extra.split():
        key, _, value = token.partition("=")
        if key == "at" and value == "ceiling":
            fields["full_height"] = True
        elif key == "at":
            fields["mount_height"] = float(value)
        elif key in ("on", "holds"):
            tags = tuple(value.split(","))
            bad = [t for t in tags if t not in SUPPORT_TAGS]
            if bad:
                raise ValueError(f"vocabulary row {name!r}: unknown support tags {bad}, expected {SUPPORT_TAGS}")
            fields[key] = tags
        elif key == "ext":
            fields["exterior"] = True
        else:
            raise ValueError(f"vocabulary row {name!r}: unknown extra {token!r}")
    if placement not in PLACEMENTS:
        raise ValueError(f"vocabulary row {name!r}: placement {placement!r}, expected one of {PLACEMENTS}")
    if (placement == MOUNTED) != (fields["mount_height"] is not None):
        raise ValueError(f"vocabulary row {name!r}: a mounted object needs at=H and only it may have one")
    if (placement == ON) != bool(fields["on"]):
        raise ValueError(f"vocabulary row {name!r}: an object placed on a support needs on=TAGS and only it")
    return CategoryPrior(name=name, rooms=rooms, placement=placement, real_size=(w, h, d), **fields)


@cache
def _raw_splits() -> dict[str, list[str]]:
    text = resources.files("softnav").joinpath("data/ovon_eval_categories.json").read_text(encoding="utf-8")
    return json.loads(text)["splits"]


# The splits, from the data: `train` (homes holding the val_seen and training-only names) and OVON's evaluation lists,
# in the file's order (a home's seed depends on its split's position here).
SPLITS: tuple[str, ...] = ("train", *_raw_splits())


def _rows(text: str) -> list[str]:
    return [ln for ln in text.strip().splitlines() if ln.strip() and not ln.lstrip().startswith("#")]


@cache
def _train_table() -> str:
    return resources.files("softnav").joinpath("data/train_categories.txt").read_text(encoding="utf-8")


@cache
def train_only_categories() -> list[str]:
    """The training-only names (`data/train_categories.txt`), in the file's order."""
    return [_parse_row(row).name for row in _rows(_train_table())]


@cache
def category_priors() -> dict[str, CategoryPrior]:
    """Every category's prior, by name; checks the tables cover exactly OVON's 113 names plus the
    training-only names, each once."""
    eval_rows, train_rows = _rows(_TABLE), _rows(_train_table())
    eval_priors = {p.name: p for p in map(_parse_row, eval_rows)}
    names = set(all_categories())
    if set(eval_priors) != names or len(eval_priors) != len(eval_rows):
        raise RuntimeError(
            f"vocabulary table disagrees with ovon_eval_categories.json: missing {sorted(names - set(eval_priors))},"
            f" extra {sorted(set(eval_priors) - names)}, rows {len(eval_rows)}"
        )
    train_priors = {p.name: p for p in map(_parse_row, train_rows)}
    clash = sorted(set(train_priors) & names)
    if clash or len(train_priors) != len(train_rows):
        raise RuntimeError(
            f"softnav/data/train_categories.txt: evaluation names {clash} or repeated rows; each training-only"
            " name must be new and listed once"
        )
    return {**eval_priors, **train_priors}


def all_categories() -> list[str]:
    """The 113 evaluation category names: val_seen, then synonyms, then unseen."""
    raw = _raw_splits()
    return [*raw["val_seen"], *raw["val_seen_synonyms"], *raw["val_unseen"]]


def evaluation_only_categories() -> list[str]:
    """Names that only evaluation homes may hold: val_seen_synonyms, then val_unseen."""
    raw = _raw_splits()
    return [*raw["val_seen_synonyms"], *raw["val_unseen"]]


def _words(name: str) -> tuple[str, ...]:
    """The name's words with a plural -s folded ("books" -> "book"), for the containment test."""
    return tuple(w[:-1] if w.endswith("s") and len(w) > 3 else w for w in name.lower().split())


def _contains(outer: tuple[str, ...], inner: tuple[str, ...]) -> bool:
    return any(outer[i : i + len(inner)] == inner for i in range(len(outer) - len(inner) + 1))


def near_duplicate_reasons(name: str, cosines: dict[str, float]) -> list[str]:
    """Why `name` may not furnish a train home ([] when it may). `cosines` maps each
    evaluation-only name to its MiniLM cosine with `name` (the caller embeds; `sim` has no torch)."""
    reasons = []
    if name in all_categories():
        reasons.append("is an evaluation name")
    words = _words(name)
    for other in evaluation_only_categories():
        if other not in cosines:
            raise KeyError(f"near_duplicate_reasons({name!r}): no cosine for evaluation-only name {other!r}")
        if cosines[other] >= NEAR_DUPLICATE_COSINE:
            reasons.append(f"cosine {cosines[other]:.3f} with {other!r}")
        if _contains(words, _words(other)) or _contains(_words(other), words):
            reasons.append(f"shares the words of {other!r}")
    if name in EVAL_SYNONYMS:
        reasons.append(f"a synonym of {EVAL_SYNONYMS[name]!r}")
    return reasons


def vocabulary_digest() -> str:
    """A digest of everything a home's contents follow from: both vocabulary tables, the
    evaluation lists and the looks (`data/appearance.json`); part of the benchmark's identity."""
    files = resources.files("softnav")
    parts = [_TABLE, _train_table()] + [
        files.joinpath(f"data/{name}").read_text(encoding="utf-8")
        for name in ("ovon_eval_categories.json", "appearance.json")
    ]
    return hashlib.sha256("\0".join(parts).encode()).hexdigest()[:16]


def _check_split(split: str) -> None:
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {', '.join(SPLITS)}")


def goal_categories(split: str) -> list[str]:
    """The goal vocabulary of a split (docs/architecture.md §6); `train` holds the val_seen names and
    the training-only names."""
    _check_split(split)
    raw = _raw_splits()
    if split == "train":
        return [*raw["val_seen"], *train_only_categories()]
    key = {"val_seen": "val_seen", "val_seen_synonyms": "val_seen_synonyms"}.get(split, "val_unseen")
    return list(raw[key])


def distractor_categories(split: str) -> list[str]:
    """Non-goal categories a split's homes also hold: val_seen names in evaluation-only splits."""
    _check_split(split)
    return [] if split in ("train", "val_seen") else list(_raw_splits()["val_seen"])


def home_categories(split: str) -> list[str]:
    """Every category a home of this split may contain."""
    return [*goal_categories(split), *distractor_categories(split)]


def category_prior(name: str) -> CategoryPrior:
    """The prior of one category; a clear error for a name outside OVON's vocabulary."""
    priors = category_priors()
    if name not in priors:
        raise KeyError(f"unknown category {name!r}; expected one of the {len(priors)} vocabulary names")
    return priors[name]
