"""A render cache's recognitions, kept apart from its frames: the part worth keeping.

Frames are cheap to render again; recognitions are what a cache build spends its time on (the
recognition window's render and the recognizer), and they are a few bytes a pose. A
:class:`RecognitionTable` holds them for every pose of a cache in one small ``.npz`` file that can
be committed or copied to another machine, where a build renders only the frames.

A table names what its recognitions were computed from (its *identity*): the world's fields that
change the recognition camera's pixels, the people's sha256, the scenes, the arcs, the
recognition mode, the reach rule and the recognizer (its settings and its models' sha256). A
table is used only for a cache of the same identity; otherwise :class:`TableMismatch` names what
changed, and nothing is rewritten. Rows not yet in a table are computed and added, so a table
can grow across builds and machines.

Arrays (``S`` scenes, ``R`` radius steps, ``A`` cached arcs): ``faces`` uint8 (S, R, A),
``nearest`` int16 (-1: no face), ``distance`` float32 (NaN without a face), ``skipped`` bool
(outside the reach rule: not computed, recorded as no face), ``done`` bool (S, R): rows held;
``gallery`` float32 (n_people, 128): the gallery embeddings the recognitions were matched against.
"""

from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from activeface.errors import ActivefaceError

TABLE_VERSION = 1
_ARRAYS = ("faces", "nearest", "distance", "skipped")


class TableMismatch(ActivefaceError, ValueError):
    """A recognition table computed from other inputs than the cache asked for."""


def identity_differences(have: Any, want: Any, path: str = "") -> list[str]:
    """Dotted paths (``world.fov_deg``, ``people_sha256[3]``) at which two identities differ."""
    if isinstance(have, dict) and isinstance(want, dict):
        return [
            difference
            for key in sorted(set(have) | set(want))
            for difference in identity_differences(
                have.get(key), want.get(key), f"{path}.{key}" if path else key
            )
        ]
    if isinstance(have, list) and isinstance(want, list) and len(have) == len(want):
        if path == "scenes" and have != want:
            return [path]  # one name for the scene list: each scene is a dict of its own
        return [
            difference
            for index, (a, b) in enumerate(zip(have, want, strict=True))
            for difference in identity_differences(a, b, f"{path}[{index}]")
        ]
    return [] if have == want else [path or "identity"]


@dataclass
class RecognitionTable:
    """Recognitions of every pose of one cache (see the module docstring for the arrays)."""

    identity: dict[str, Any]
    gallery: NDArray[np.float32]
    faces: NDArray[np.uint8]
    nearest: NDArray[np.int16]
    distance: NDArray[np.float32]
    skipped: NDArray[np.bool_]
    done: NDArray[np.bool_]

    @classmethod
    def empty(
        cls, identity: dict[str, Any], gallery: NDArray[np.float32], shape: tuple[int, int, int]
    ) -> RecognitionTable:
        """A table of ``shape`` (scenes, radius steps, arcs) with no rows done."""
        return cls(
            identity=identity,
            gallery=np.asarray(gallery, np.float32),
            faces=np.zeros(shape, np.uint8),
            nearest=np.full(shape, -1, np.int16),
            distance=np.full(shape, np.nan, np.float32),
            skipped=np.zeros(shape, np.bool_),
            done=np.zeros(shape[:2], np.bool_),
        )

    @classmethod
    def load(cls, path: Path) -> RecognitionTable:
        """Read a table; a file that is not one is a :class:`TableMismatch`."""
        try:
            with np.load(path, allow_pickle=False) as data:
                header = json.loads(str(data["header"]))
                arrays = {name: data[name] for name in (*_ARRAYS, "done", "gallery")}
        except (OSError, ValueError, KeyError) as error:
            raise TableMismatch(f"{path} is not a recognition table ({error})") from None
        if header.get("version") != TABLE_VERSION:
            raise TableMismatch(
                f"{path} is a recognition table of version {header.get('version')}, "
                f"expected {TABLE_VERSION}: delete it to compute the recognitions again"
            )
        return cls(identity=header["identity"], **arrays)

    def check(self, identity: dict[str, Any], path: Path) -> None:
        """Raise :class:`TableMismatch` naming what differs unless the table is of ``identity``."""
        differences = identity_differences(self.identity, identity)
        if differences:
            shown = ", ".join(differences[:6]) + (" ..." if len(differences) > 6 else "")
            raise TableMismatch(
                f"the recognition table {path} was computed from other inputs ({shown} "
                "changed): use the people, cache settings and recognizer it names, or another "
                "table file"
            )

    def row(self, scene: int, row: int) -> dict[str, NDArray[Any]]:
        """One radius row's arrays (``faces``, ``nearest``, ``distance``, ``skipped``)."""
        return {name: getattr(self, name)[scene, row].copy() for name in _ARRAYS}

    def set_row(self, scene: int, row: int, arrays: dict[str, NDArray[Any]]) -> None:
        for name in _ARRAYS:
            getattr(self, name)[scene, row] = arrays[name]
        self.done[scene, row] = True

    def save(self, path: Path) -> None:
        """Write the table atomically (a temporary file renamed over ``path``)."""
        buffer = io.BytesIO()
        header = json.dumps({"version": TABLE_VERSION, "identity": self.identity}, sort_keys=True)
        np.savez_compressed(
            buffer,
            header=np.array(header),
            gallery=self.gallery,
            done=self.done,
            **{name: getattr(self, name) for name in _ARRAYS},
        )
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(f".{path.name}.{os.getpid()}.partial")
        partial.write_bytes(buffer.getvalue())
        partial.replace(path)
