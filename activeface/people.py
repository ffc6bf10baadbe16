"""The on-disk layout of simulated people (``activeface humans build``), shared by every process.

A people root holds one folder per person with an ``identity.json`` card, the mesh and texture,
and, once ``humans gallery`` has run, a ``gallery.png``; the folder name is the identity name.
"""

from __future__ import annotations

from pathlib import Path

from activeface.errors import ActivefaceError


class PeopleNotFound(ActivefaceError, FileNotFoundError):
    """No exported person where people were expected."""


def people_dirs(root: Path) -> list[Path]:
    """The exported people under ``root`` (folders holding an identity.json), sorted."""
    found = sorted(card.parent for card in root.rglob("identity.json"))
    if not found:
        raise PeopleNotFound(
            f"no people (identity.json files) under {root} (see `activeface humans build`)"
        )
    return found


def cached_people_root(seed: int, count: int) -> Path:
    """Where the demo and the evaluation keep the ``count`` people of ``seed`` they build."""
    from activeface.paths import default_cache_dir

    return default_cache_dir() / "people" / f"seed{seed}-n{count}"


def ensure_people(seed: int, count: int) -> list[Path]:
    """The ``count`` people of ``seed`` under :func:`cached_people_root`, built there first when
    missing (into a ``.partial`` folder renamed when complete, so a crash leaves no half root).
    Needs the simulator's dependencies."""
    from activeface.sim.humans import build_people

    root = cached_people_root(seed, count)
    if not root.is_dir():
        partial = root.with_name(root.name + ".partial")
        build_people(seed=seed, count=count, out_root=partial)
        partial.rename(root)
    return people_dirs(root)
