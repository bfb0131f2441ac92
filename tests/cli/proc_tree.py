"""The process tree from /proc, for tests that check which processes a command leaves behind (Linux)."""
from __future__ import annotations

from pathlib import Path


def parents() -> dict[int, int]:
    """pid -> parent pid of every process now running (those that vanish while read are left out)."""
    out = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                out[int(entry.name)] = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
    return out


def descendants(*roots: int) -> set[int]:
    """Every process below `roots` (children, grandchildren, ...), the roots themselves excluded."""
    tree = parents()
    found, todo = set(), list(roots)
    while todo:
        p = todo.pop()
        kids = {c for c, pp in tree.items() if pp == p} - found
        found |= kids
        todo.extend(kids)
    return found
