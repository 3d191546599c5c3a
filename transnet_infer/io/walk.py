"""Walking an input tree once per real directory, whatever its symbolic links do; and what is
wrong with a path where a file should be.

Links to folders are followed (a capture folder may well be a link to another disk), but a real
directory is entered only once: a link back to the folder itself or to one above it (``self ->
.``, ``loop -> ..``) is a loop, and a second way into a directory already walked (an alias
``latest -> run1``) is a duplicate. Either is left out and noted, so that no frame is read
twice and no walk goes round forever; the readers expose the notes and ``predict`` prints them.
"""

from __future__ import annotations

import re
from pathlib import Path


def file_problem(path: Path) -> str | None:
    """Why ``path`` cannot be read as a file (``"missing file"``, ``"is a directory, not a
    file"``), or None when it is one (or a link to one)."""
    if path.is_file():
        return None
    return "is a directory, not a file" if path.is_dir() else "missing file"


def natural_key(text: str) -> tuple:
    """Sort key that orders embedded numbers by value: ``set2`` before ``set10``."""
    parts = re.split(r"(\d+)", text)
    return tuple((0, int(part), part) if part.isdigit() else (1, 0, part) for part in parts)


class TreeWalk:
    """The sub-folders of an input tree, each real directory once.

    Parameters
    ----------
    start : Path
        The folder the walk starts from (counted as walked).

    Attributes
    ----------
    notes : list of str
        One line per folder left out: ``<path>: symbolic link to <target>: <why>; not followed``.
    """

    def __init__(self, start: Path):
        self.notes: list[str] = []
        self._walked: dict[Path, Path] = {}
        self.enter(Path(start))

    def enter(self, folder: Path) -> bool:
        """Record that ``folder`` is walked now; False (and a note) when its directory already was."""
        real = folder.resolve()
        first = self._walked.get(real)
        if first is None:
            self._walked[real] = folder
            return True
        how = f"symbolic link to {real}" if folder.is_symlink() else "a folder"
        self.notes.append(f"{folder}: {how} already read as {first}: its frames would be read twice; not followed")
        return False

    def subfolders(self, folder: Path) -> list[Path]:
        """The non-hidden sub-folders of ``folder`` in walk order, less links back up the tree.

        Real sub-folders come first, then links, each group in natural order, so that an alias
        beside its target is the one :meth:`enter` leaves out. A link to ``folder`` itself or to
        a folder above it is a loop: noted and left out.
        """
        children = [c for c in Path(folder).iterdir() if not c.name.startswith(".") and c.is_dir()]
        children.sort(key=lambda c: (c.is_symlink(), natural_key(c.name)))
        here = Path(folder).resolve()
        kept = []
        for child in children:
            real = child.resolve()
            if real == here or real in here.parents:
                self.notes.append(f"{child}: symbolic link to {real}, a folder above it: a loop; not followed")
            else:
                kept.append(child)
        return kept
