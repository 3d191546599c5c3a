"""The category table of docs/SPEC.md §2.1: ids, names, symmetries, and object-name parsing.

Mean sizes are not here: they are measured on training meshes and travel with the models
(the manifest). This module is the one place in code that holds that table.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

SYMMETRIES = ("none", "axial", "two_fold")


@dataclass(frozen=True)
class CategoryInfo:
    """One row of the category table (docs/SPEC.md §2.1)."""

    id: int
    name: str
    symmetry: str


CATEGORIES: tuple[CategoryInfo, ...] = (
    CategoryInfo(1, "bottle", "axial"),
    CategoryInfo(2, "bowl", "axial"),
    CategoryInfo(3, "container", "two_fold"),
    CategoryInfo(4, "tableware", "none"),
    CategoryInfo(5, "water_cup", "axial"),
    CategoryInfo(6, "wine_cup", "axial"),
)

BY_NAME = {c.name: c for c in CATEGORIES}
BY_ID = {c.id: c for c in CATEGORIES}

_INSTANCE_SUFFIX = re.compile(r"_\d+$")


def category_of_object(name: str) -> CategoryInfo | None:
    """Category of an object name, or None when it maps to none of the six.

    The category is the name with a trailing ``_<digits>`` removed (ClearPose convention), in
    any case: ``water_cup_3`` and ``Water_Cup_3`` are water_cups, ``beaker_1`` maps to nothing.
    """
    return BY_NAME.get(_INSTANCE_SUFFIX.sub("", name.strip()).lower())
