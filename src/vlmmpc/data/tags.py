"""Scene tags from the nuScenes description text (SPEC §1).

``scene.description`` is a human-written, comma-separated list ("Night, after rain, many peds,
..."). Word matching, case-insensitive, per comma-separated phrase: ``night`` (also
``nighttime``, ``nightfall``); ``rain`` (also ``rainy``, ``raining``, ``rainfall``) but not
after ``after`` in the same phrase (``after rain``, ``after the heavy rain``); ``parking lot``;
``intersection`` (the loader also sets it from the map).
"""

from __future__ import annotations

import re

from vlmmpc.types import SceneTags

_WORD = re.compile(r"[a-z]+")
RAIN_WORDS = frozenset({"rain", "rainy", "raining", "rainfall"})
NIGHT_WORDS = frozenset({"night", "nighttime", "nightfall", "nights"})


def _phrases(description: str) -> list[list[str]]:
    return [_WORD.findall(p) for p in description.lower().split(",")]


def description_flags(description: str) -> dict[str, bool]:
    """``{"rain", "night", "intersection", "parking_lot"}`` as the description states them."""
    rain = night = inter = parking = False
    for words in _phrases(description):
        for i, w in enumerate(words):
            if w in NIGHT_WORDS:
                night = True
            elif w in RAIN_WORDS and "after" not in words[:i]:  # "after rain", "after the heavy rain"
                rain = True
            elif w in ("intersection", "intersections"):
                inter = True
            elif w == "parking" and i + 1 < len(words) and words[i + 1] in ("lot", "lots"):
                parking = True
    return {"rain": rain, "night": night, "intersection": inter, "parking_lot": parking}


def tags_from(description: str, *, map_intersection: bool | None = None) -> SceneTags:
    """Tags from the description; the map's intersection flag, when known, is OR-ed in."""
    f = description_flags(description)
    return SceneTags(rain=f["rain"], night=f["night"],
                     intersection=f["intersection"] or bool(map_intersection),
                     parking_lot=f["parking_lot"])
