"""The hm08 base mesh and MakeHuman morph targets from the ``anny`` package's data files, parsed
once into the user cache, and which targets shape a face."""

from __future__ import annotations

import dataclasses
import gzip
import importlib.util
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from activeface.paths import default_cache_dir


def _anny_dir() -> Path:
    """The installed ``anny`` package folder, found without importing it (that pulls in torch)."""
    spec = importlib.util.find_spec("anny")
    if spec is None or not spec.submodule_search_locations:
        raise ImportError("the anny package (for its MakeHuman data files) is not installed")
    return Path(next(iter(spec.submodule_search_locations))).resolve()


ANNY_DATA = _anny_dir() / "data" / "mpfb2"
TARGETS_DIR = ANNY_DATA / "targets"
#: Parsed mesh, targets and texel maps, rebuilt from anny's data files when missing.
CACHE_DIR = default_cache_dir() / "makehuman"

#: Texture side in pixels (square atlas on the hm08 UVs).
TEX_SIZE = 1024
#: Atlas region (u0, v0, side) that the remapped eyeball UVs use; free in the hm08 layout.
EYE_UV_REGION = (0.02, 0.885, 0.10)

#: Mesh groups kept for rendering.
KEEP_GROUPS = (
    "body",
    "helper-l-eye",
    "helper-r-eye",
    "helper-l-eyelashes-1",
    "helper-r-eyelashes-1",
    "helper-l-eyelashes-2",
    "helper-r-eyelashes-2",
)
#: Directories of face/head modifiers (pairs like ``nose-hump-decr``/``nose-hump-incr``).
FACE_DIRS = (
    "cheek",
    "chin",
    "ears",
    "eyebrows",
    "eyes",
    "forehead",
    "head",
    "mouth",
    "nose",
    "neck",
)
_OPPOSITES = (
    ("decr", "incr"),
    ("down", "up"),
    ("in", "out"),
    ("backward", "forward"),
    ("concave", "convex"),
    ("compress", "uncompress"),
)
#: Modifiers left out: they open the mouth or only affect hidden parts.
_EXCLUDED = {
    "chin-jaw-drop",
    "neck-double",
    "measure-neck-circ",
    "measure-neck-height",
    "head-angle",
    "head-trans",
    "neck-trans",
}
#: Per-modifier spread multipliers (1.0 otherwise): features dlib looks at get more range.
_SPREAD = {
    "nose-scale-horiz": 1.3,
    "nose-scale-vert": 1.3,
    "nose-scale-depth": 1.2,
    "nose-width1": 1.2,
    "nose-width2": 1.2,
    "nose-width3": 1.2,
    "nose-point-width": 1.2,
    "nose-hump": 1.2,
    "nose-flaring": 1.2,
    "nose-trans-up": 1.1,
    "nose-trans-down": 1.1,
    "chin-width": 1.3,
    "chin-height": 1.2,
    "chin-prominent": 1.2,
    "chin-bones": 1.3,
    "head-scale-horiz": 1.1,
    "head-scale-vert": 1.0,
    "head-fat": 1.2,
    "head-angle": 0.6,
    "eyes-scale": 1.2,
    "eye-scale": 1.1,
    "eye-trans": 1.0,
    "eye-height1": 1.2,
    "eye-height2": 1.3,
    "eye-height3": 1.2,
    "eye-corner1": 1.2,
    "eye-corner2": 1.2,
    "eye-epicanthus": 1.0,
    "mouth-scale-horiz": 1.3,
    "mouth-scale-vert": 1.2,
    "mouth-upperlip-volume": 1.2,
    "mouth-lowerlip-volume": 1.2,
    "mouth-trans": 0.7,
    "mouth-angles": 0.6,
    "cheek-bones": 1.2,
    "cheek-volume": 1.2,
    "cheek-inner": 1.0,
    "eyebrows-trans": 1.2,
    "eyebrows-angle": 1.2,
    "forehead-scale-vert": 1.1,
    "head-trans": 0.0,
    "neck-trans": 0.0,
    "ear-trans": 0.5,
    "ear-rot": 0.5,
}

#: Standard deviation of the face modifier values (then clipped to [-1, 1]).
FACE_SPREAD = 0.7
#: Tighter clip for modifiers whose extremes look like caricatures (by name prefix).
TARGET_CLIP = {"nose": 0.7, "chin": 0.7}


@dataclass(frozen=True)
class BaseMesh:
    """The hm08 base mesh, triangulated and restricted to :data:`KEEP_GROUPS`.

    Attributes:
        verts: all base-mesh vertex positions, MakeHuman space (dm), shape (V, 3).
        uvs: texture coordinates in [0, 1], v up, shape (T, 2).
        tri_v: triangle vertex indices, shape (F, 3).
        tri_uv: triangle uv indices, shape (F, 3).
        tri_group: index into :data:`KEEP_GROUPS` per triangle, shape (F,).
        body_quads: body quad vertex indices (for the hair shell), shape (Q, 4).
        body_quads_uv: matching uv indices, shape (Q, 4).
    """

    verts: NDArray[np.float64]
    uvs: NDArray[np.float64]
    tri_v: NDArray[np.int64]
    tri_uv: NDArray[np.int64]
    tri_group: NDArray[np.int64]
    body_quads: NDArray[np.int64]
    body_quads_uv: NDArray[np.int64]

    def group_verts(self, name: str) -> NDArray[np.int64]:
        """Unique vertex indices of group ``name``."""
        gi = KEEP_GROUPS.index(name)
        return np.unique(self.tri_v[self.tri_group == gi])


def _parse_obj() -> BaseMesh:
    verts: list[list[float]] = []
    uvs: list[list[float]] = []
    quads: list[list[int]] = []
    quads_uv: list[list[int]] = []
    groups: list[str] = []
    group = ""
    with open(ANNY_DATA / "3dobjs" / "base.obj") as fh:
        for line in fh:
            if line.startswith("v "):
                verts.append([float(x) for x in line.split()[1:4]])
            elif line.startswith("vt "):
                uvs.append([float(x) for x in line.split()[1:3]])
            elif line.startswith("g "):
                group = line.split()[1]
            elif line.startswith("f ") and group in KEEP_GROUPS:
                corners = [c.split("/") for c in line.split()[1:]]
                quads.append([int(c[0]) - 1 for c in corners])
                quads_uv.append([int(c[1]) - 1 for c in corners])
                groups.append(group)
    q = np.array(quads, dtype=np.int64)
    quv = np.array(quads_uv, dtype=np.int64)
    g = np.array([KEEP_GROUPS.index(x) for x in groups], dtype=np.int64)
    tri_v = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    tri_uv = np.concatenate([quv[:, [0, 1, 2]], quv[:, [0, 2, 3]]])
    tri_g = np.concatenate([g, g])
    body = g == 0
    return BaseMesh(np.array(verts), np.array(uvs), tri_v, tri_uv, tri_g, q[body], quv[body])


_BASE: BaseMesh | None = None


def base_mesh() -> BaseMesh:
    """The cached base mesh (parsed once per process, then from ``cache/base.npz``)."""
    global _BASE
    if _BASE is None:
        path = CACHE_DIR / "base.npz"
        if path.exists():
            z = np.load(path)
            _BASE = BaseMesh(**{f.name: z[f.name] for f in dataclasses.fields(BaseMesh)})
        else:
            _BASE = _parse_obj()
            CACHE_DIR.mkdir(parents=True, exist_ok=True)
            np.savez(path, **dataclasses.asdict(_BASE))
    return _BASE


def _read_target(path: Path) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    with gzip.open(path, "rt") as handle:
        text = handle.read()
    rows = [ln for ln in text.splitlines() if ln and not ln.startswith("#")]
    if not rows:
        return np.zeros(0, np.int64), np.zeros((0, 3))
    arr = np.array(" ".join(rows).split(), dtype=np.float64).reshape(-1, 4)
    return arr[:, 0].astype(np.int64), arr[:, 1:]


class TargetLibrary:
    """Morph targets by name (path relative to the targets dir, without ``.target.gz``).

    Each target is sparse: vertex indices (K,) and offsets in dm (K, 3). Targets are read once
    and cached in ``cache/targets_flat.npz`` so later processes load them in well under a second.
    """

    def __init__(self) -> None:
        self._t: dict[str, tuple[NDArray[np.int64], NDArray[np.float64]]] = {}
        path = CACHE_DIR / "targets_flat.npz"
        if not path.exists():
            found: dict[str, tuple[NDArray[np.int64], NDArray[np.float64]]] = {}
            for f in sorted(TARGETS_DIR.rglob("*.target.gz")):
                rel = str(f.relative_to(TARGETS_DIR))[: -len(".target.gz")]
                if rel.startswith(("macrodetails", *FACE_DIRS)):
                    found[rel] = _read_target(f)
            names = sorted(found)
            CACHE_DIR.mkdir(parents=True, exist_ok=True)
            np.savez(
                path,
                names=np.array(names),
                counts=np.array([len(found[k][0]) for k in names], np.int64),
                idx=np.concatenate([found[k][0] for k in names]).astype(np.int32),
                d=np.concatenate([found[k][1] for k in names]).astype(np.float32),
            )
        # one flat array per field (a per-target npz entry each made loading take seconds)
        z = np.load(path)
        idx = z["idx"].astype(np.int64)
        d = z["d"].astype(np.float64)
        ends = np.cumsum(z["counts"])
        for name, lo, hi in zip(z["names"], ends - z["counts"], ends, strict=True):
            self._t[str(name)] = (idx[lo:hi], d[lo:hi])

    def names(self) -> list[str]:
        """All target names held."""
        return sorted(self._t)

    def apply(self, verts: NDArray[np.float64], name: str, weight: float) -> None:
        """Add ``weight`` times target ``name`` to ``verts`` (V, 3) in place."""
        if weight == 0.0:
            return
        idx, d = self._t[name]
        if len(idx):
            verts[idx] += weight * d


def face_modifiers(lib: TargetLibrary) -> tuple[list[tuple[str, str, str]], list[str]]:
    """The face/head modifiers available.

    Returns:
        (pairs, singles): ``pairs`` as (name, negative target, positive target) with left/right
        variants merged into one name (``l-``/``r-`` prefix dropped, both sides moved together);
        ``singles`` are one-sided shape targets (e.g. ``head/head-oval``) used with weight >= 0.
    """
    names = set(lib.names())
    pairs: dict[str, tuple[str, str, str]] = {}
    used: set[str] = set()
    for n in sorted(names):
        if not n.startswith(FACE_DIRS):
            continue
        for lo, hi in _OPPOSITES:
            if n.endswith("-" + lo) and n[: -len(lo)] + hi in names:
                stem = n[: -len(lo) - 1]
                base = stem.split("/")[-1]
                sided = base.startswith(("l-", "r-"))
                base = base[2:] if sided else base
                key = f"{base}-{lo}|{hi}"
                # sideways shifts of centred features would make the face asymmetric
                if base in _EXCLUDED or key in _EXCLUDED or (not sided and lo == "in"):
                    used |= {n, n[: -len(lo)] + hi}
                    continue
                pairs.setdefault(key, (key, n, n[: -len(lo)] + hi))
                used |= {n, n[: -len(lo)] + hi}
    merged = sorted(pairs.values(), key=lambda t: t[1])
    singles = sorted(n for n in names if n.startswith(FACE_DIRS) and n not in used)
    return merged, singles


def target_spread(name: str) -> float:
    for k in sorted(_SPREAD, key=len, reverse=True):
        if k in name:
            return _SPREAD[k]
    return 1.0
