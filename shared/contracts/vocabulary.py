"""Words and numbers more than one service must agree on: object categories and their synonyms,
colour words, occupancy classes and costmap values.

Kept here, not in the service that first needed them, so that no service imports another's package:
the simulator builds furniture of these categories, perception labels detections with them, the
rules brain reads instructions with them, and the planner searches the costmap perception builds.
"""

from __future__ import annotations

from enum import IntEnum

# -- object categories ----------------------------------------------------------------------------

OBJECT_WORDS: dict[str, tuple[str, ...]] = {
    "sofa": ("sofa", "couch"),
    "armchair": ("armchair", "easy chair"),
    "coffee_table": ("coffee table", "low table"),
    "tv": ("tv", "television"),
    "rug": ("rug", "carpet"),
    "plant": ("plant", "potted plant"),
    "lamp": ("lamp", "floor lamp"),
    "bookshelf": ("bookshelf", "bookcase", "shelf"),
    "counter": ("counter", "kitchen counter", "worktop"),
    "fridge": ("fridge", "refrigerator"),
    "oven": ("oven", "stove", "cooker"),
    "sink": ("sink", "washbasin"),
    "table": ("table", "dining table"),
    "chair": ("chair",),
    "bed": ("bed",),
    "nightstand": ("nightstand", "bedside table"),
    "wardrobe": ("wardrobe", "closet"),
    "dresser": ("dresser", "chest of drawers"),
    "toilet": ("toilet",),
    "bathtub": ("bathtub", "bath", "tub"),
    "cabinet": ("cabinet", "cupboard"),
    "desk": ("desk",),
    "washing_machine": ("washing machine", "washer"),
}
"""Object category -> the words an instruction or a question may use for it (the category's own first)."""

STRUCTURE = frozenset({"wall", "floor", "ceiling"})
"""Labels of the building itself: never objects to detect or go to."""


def label_matches(label: str, query: str) -> bool:
    """'couch' matches sofa, 'refrigerator' matches fridge: the categories' synonyms."""
    q = query.strip().lower().replace("_", " ")
    if q in (label, label.replace("_", " ")):
        return True
    words = OBJECT_WORDS.get(label, ())
    return q in words or (q.endswith("s") and q[:-1] in words)


def known_labels() -> dict[str, str]:
    """Every word a person may use for an object -> the category it names."""
    out = {}
    for name, words in OBJECT_WORDS.items():
        out[name.replace("_", " ")] = name
        for word in words:
            out[word] = name
    return out


# -- colours --------------------------------------------------------------------------------------

COLOUR_NAMES = ("black", "grey", "white", "red", "orange", "yellow", "green", "blue", "purple", "pink", "brown",
                "beige")
"""Basic colour terms a pixel can be named with (Berlin & Kay's eleven, plus beige)."""

COLOUR_WORDS: dict[str, tuple[str, ...]] = {
    **{name: (name,) for name in COLOUR_NAMES},
    "gray": ("grey",), "silver": ("grey", "white"), "cream": ("beige", "white"), "ivory": ("white", "beige"),
    "tan": ("beige", "brown"), "violet": ("purple",), "navy": ("blue",), "golden": ("yellow",), "gold": ("yellow",),
    "wooden": ("brown",),
}
"""Words people use for colours -> the names that count as that colour. Silver cannot be told from grey
or white without specular cues, so it accepts either."""


def colour_score(colours: dict[str, float], word: str) -> float:
    """How much of an object is the colour a person named (``COLOUR_WORDS`` synonyms); 0 for unknown words."""
    return sum(colours.get(name, 0.0) for name in COLOUR_WORDS.get(word.lower(), ()))


# -- maps -----------------------------------------------------------------------------------------

class Occupancy(IntEnum):
    """Classes of the occupancy grid perception's ``map`` returns (``grid``)."""

    UNKNOWN = 0
    FREE = 1
    OCCUPIED = 2


class Cost(IntEnum):
    """Costmap values, Nav2's convention (uint8): 0 free, 1..252 decaying inflation, then these three.

    Inscribed and lethal cells are impassable; unknown cells are passable at a premium (the planner's
    ``unknown_cost``), so it can plan into unexplored space.
    """

    FREE = 0
    MAX_INFLATED = 252
    INSCRIBED = 253
    LETHAL = 254
    UNKNOWN = 255
