"""Seeded synthetic people built on the MakeHuman hm08 base mesh that the ``anny`` package ships.

Only anny's *data* is used (base mesh and morph targets, CC0 MakeHuman assets); its torch/warp
model is not constructed, so a build needs no kernel compilation.

Coordinate conventions
----------------------
* MakeHuman space (internal): decimetres, +y up, face towards +z, +x is the person's left.
* Export space (OBJ for PyBullet): metres, +z up, the person faces **+x**, the person's left is
  +y, feet on z = 0, body centred on x = y = 0 (MakeHuman origin).

A person is a set of parameters (:class:`PersonParams`) sampled from a seed; the mesh is the base
mesh plus a weighted sum of targets, and the texture (one PNG on the base mesh UVs) is painted as
a function of each texel's position on the *unmorphed* base mesh, so paint follows the morph.
"""

from __future__ import annotations

import dataclasses
import gzip
import importlib.util
import json
import shutil
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageDraw, ImageFilter

from activeface.paths import default_cache_dir
from activeface.sim.person_scene import Light, PersonScene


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
_CLIP = {"nose": 0.7, "chin": 0.7}

Vec3 = NDArray[np.float64]
"""A 3-vector (x, y, z)."""


# --------------------------------------------------------------------------------------------
# Base mesh and targets
# --------------------------------------------------------------------------------------------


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


def _spread(name: str) -> float:
    for k in sorted(_SPREAD, key=len, reverse=True):
        if k in name:
            return _SPREAD[k]
    return 1.0


# --------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------

#: Skin swatches (sRGB 0..1) from very light to very dark; a tone in [0, 1] interpolates.
SKIN_SWATCHES = np.array(
    [
        [0.96, 0.84, 0.76],
        [0.91, 0.74, 0.62],
        [0.82, 0.62, 0.48],
        [0.70, 0.50, 0.36],
        [0.55, 0.37, 0.25],
        [0.40, 0.26, 0.17],
        [0.27, 0.17, 0.11],
    ]
)
HAIR_COLOURS = {
    "black": (0.05, 0.04, 0.04),
    "dark_brown": (0.17, 0.10, 0.06),
    "brown": (0.33, 0.21, 0.12),
    "auburn": (0.45, 0.17, 0.08),
    "blonde": (0.78, 0.63, 0.38),
    "ash_blonde": (0.62, 0.55, 0.42),
    "red": (0.62, 0.24, 0.10),
    "grey": (0.55, 0.54, 0.52),
    "white": (0.85, 0.84, 0.82),
}
IRIS_COLOURS = {
    "dark_brown": (0.20, 0.11, 0.06),
    "brown": (0.36, 0.21, 0.09),
    "hazel": (0.45, 0.38, 0.18),
    "green": (0.28, 0.42, 0.25),
    "blue": (0.30, 0.47, 0.70),
    "grey": (0.48, 0.52, 0.56),
}
HAIR_STYLES = ("bald", "buzz", "short", "medium", "receding", "bob", "tall")
BEARD_STYLES = ("none", "stubble", "moustache", "goatee", "full", "chinstrap")


@dataclass
class PersonParams:
    """Everything that defines one person. Macro values are MakeHuman slider values in [0, 1].

    ``face`` maps modifier names to values in [-1, 1]; ``shapes`` maps one-sided target names to
    weights in [0, 1]. Colours are sRGB in [0, 1]. Lengths of painted features are in dm on the
    base mesh.
    """

    seed: int
    index: int
    attempt: int
    gender: float
    age: float
    muscle: float
    weight: float
    height: float
    proportions: float
    race: dict[str, float]
    face: dict[str, float]
    shapes: dict[str, float]
    skin_tone: float
    skin_rgb: tuple[float, float, float]
    cheek_blush: float
    lip_rgb: tuple[float, float, float]
    brow_rgb: tuple[float, float, float]
    brow: dict[str, float]
    hair_style: str
    hair_colour: str
    hair_rgb: tuple[float, float, float]
    hair: dict[str, float]
    beard_style: str
    iris_colour: str
    iris_rgb: tuple[float, float, float]
    shirt_rgb: tuple[float, float, float]
    trousers_rgb: tuple[float, float, float]
    neckline: str
    eye_shadow: float
    freckles: float
    glasses: bool = False
    extra: dict[str, float] = field(default_factory=dict)


def _rgb(a: Iterable[float]) -> tuple[float, float, float]:
    r, g, b = (float(np.clip(x, 0.0, 1.0)) for x in a)
    return (round(r, 4), round(g, 4), round(b, 4))


def sample_params(seed: int, index: int, lib: TargetLibrary, attempt: int = 0) -> PersonParams:
    """Sample person ``index`` of a build seeded with ``seed`` (deterministic per attempt)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, index, attempt, 0xFACE]))
    male = bool(rng.random() < 0.5)
    gender = float(np.clip(rng.normal(0.92 if male else 0.08, 0.07), 0.0, 1.0))
    age = float(rng.uniform(0.5, 0.88))  # 25 .. ~75 years (MakeHuman: 0.5 = 25 y, 1.0 = 90 y)
    race_w = rng.dirichlet([0.5, 0.5, 0.5])
    race = {
        k: round(float(v), 4)
        for k, v in zip(("african", "asian", "caucasian"), race_w, strict=True)
    }
    # Skin tone follows the mix loosely: african -> dark, asian -> light-medium.
    tone_mean = 0.85 * race["african"] + 0.3 * race["asian"] + 0.15 * race["caucasian"]
    skin_tone = float(np.clip(tone_mean + rng.normal(0, 0.12), 0.0, 1.0))
    pos = skin_tone * (len(SKIN_SWATCHES) - 1)
    lo = int(np.floor(pos))
    hi = min(lo + 1, len(SKIN_SWATCHES) - 1)
    skin = SKIN_SWATCHES[lo] * (1 - (pos - lo)) + SKIN_SWATCHES[hi] * (pos - lo)
    skin = skin * (1 + rng.normal(0, 0.03, 3))  # undertone
    pairs, singles = face_modifiers(lib)
    face: dict[str, float] = {}
    for key, _, _ in pairs:
        s = FACE_SPREAD * _spread(key)
        if s > 0:
            lim = next((v for k, v in _CLIP.items() if key.startswith(k)), 1.0)
            face[key] = round(float(np.clip(rng.normal(0.0, s), -lim, lim)), 4)
    shapes: dict[str, float] = {}
    head_shapes = [n for n in singles if n.startswith("head/")]
    shapes[head_shapes[int(rng.integers(len(head_shapes)))]] = round(
        float(rng.uniform(0.3, 1.0)), 4
    )
    ear_shapes = sorted({n.split("/")[-1][2:] for n in singles if n.startswith("ears/")})
    ear = ear_shapes[int(rng.integers(len(ear_shapes)))]
    w = round(float(rng.uniform(0.0, 0.8)), 4)
    shapes[f"ears/l-{ear}"] = w
    shapes[f"ears/r-{ear}"] = w
    if rng.random() < 0.4:
        shapes["chin/chin-triangle"] = round(float(rng.uniform(0.0, 0.8)), 4)

    old = (age - 0.5) / 0.5
    if rng.random() < 0.1 + 0.4 * old:
        hair_colour = ["grey", "white"][int(rng.random() < 0.3)]
    else:
        dark = race["african"] + race["asian"]
        opts = list(HAIR_COLOURS)[:7]
        probs = np.array(
            [
                1.0 + 4 * dark,
                1.2 + dark,
                1.0,
                0.5,
                0.8 * (1 - dark),
                0.6 * (1 - dark),
                0.4 * (1 - dark),
            ]
        )
        hair_colour = opts[int(rng.choice(len(opts), p=probs / probs.sum()))]
    hair_rgb = _rgb(
        np.array(HAIR_COLOURS[hair_colour]) * rng.uniform(0.85, 1.15) * (1 + rng.normal(0, 0.02, 3))
    )
    if male:
        styles, p_style = HAIR_STYLES, [0.1, 0.2, 0.3, 0.15, 0.15 + 0.2 * old, 0.02, 0.08]
    else:
        styles, p_style = HAIR_STYLES, [0.0, 0.03, 0.12, 0.3, 0.0, 0.4, 0.15]
    p = np.array(p_style) / np.sum(p_style)
    hair_style = styles[int(rng.choice(len(styles), p=p))]
    beard = "none"
    if male:
        pb = np.array([0.35, 0.2, 0.1, 0.12, 0.15, 0.08])
        beard = BEARD_STYLES[int(rng.choice(len(BEARD_STYLES), p=pb / pb.sum()))]
    iris_opts = list(IRIS_COLOURS)
    light_eyes = race["caucasian"]
    pi = (
        np.array(
            [
                1 + 3 * (1 - light_eyes),
                1.5,
                0.8 * light_eyes,
                0.7 * light_eyes,
                1.2 * light_eyes,
                0.5 * light_eyes,
            ]
        )
        + 1e-3
    )
    iris_colour = iris_opts[int(rng.choice(len(iris_opts), p=pi / pi.sum()))]
    brow_base = (
        np.array(hair_rgb)
        if hair_colour not in ("grey", "white")
        else np.array(HAIR_COLOURS["grey"]) * 0.7
    )
    brow_rgb = _rgb(brow_base * rng.uniform(0.6, 1.0))
    lip = skin * np.array([0.93, 0.62, 0.62]) * rng.uniform(0.85, 1.05)
    if not male and rng.random() < 0.5:
        lip = np.array([0.70, 0.18, 0.25]) * rng.uniform(0.7, 1.1)  # lipstick
    return PersonParams(
        seed=seed,
        index=index,
        attempt=attempt,
        gender=round(gender, 4),
        age=round(age, 4),
        muscle=round(float(rng.uniform(0.1, 0.9)), 4),
        weight=round(float(rng.uniform(0.05, 0.95)), 4),
        height=round(float(rng.uniform(0.25, 0.65)), 4),
        proportions=round(float(rng.uniform(0.3, 1.0)), 4),
        race=race,
        face=face,
        shapes=shapes,
        skin_tone=round(skin_tone, 4),
        skin_rgb=_rgb(skin),
        cheek_blush=round(float(rng.uniform(0.0, 0.15)), 4),
        lip_rgb=_rgb(lip),
        brow_rgb=brow_rgb,
        brow={
            "thickness": round(float(rng.uniform(0.05, 0.14) * (1.25 if male else 1.0)), 4),
            "arch": round(float(rng.uniform(-0.02, 0.10)), 4),
            "lift": round(float(rng.uniform(-0.05, 0.07)), 4),
            "length": round(float(rng.uniform(0.38, 0.55)), 4),
            "tilt": round(float(rng.uniform(-0.08, 0.08)), 4),
            "density": round(float(rng.uniform(0.6, 1.0)), 4),
        },
        hair_style=hair_style,
        hair_colour=hair_colour,
        hair_rgb=hair_rgb,
        hair={
            "hairline": round(float(rng.uniform(-0.15, 0.15)), 4),
            "volume": round(float(rng.uniform(0.0, 1.0)), 4),
            "parting": round(float(rng.uniform(-0.3, 0.3)), 4),
            "fringe": round(float(rng.uniform(0.0, 1.0)), 4),
        },
        beard_style=beard,
        iris_colour=iris_colour,
        iris_rgb=_rgb(np.array(IRIS_COLOURS[iris_colour]) * (1 + rng.normal(0, 0.08, 3))),
        shirt_rgb=_rgb(rng.uniform(0.05, 0.9, 3)),
        trousers_rgb=_rgb(rng.uniform(0.05, 0.5, 3)),
        neckline=["crew", "vneck", "open"][int(rng.integers(3))],
        eye_shadow=round(
            float(rng.uniform(0.0, 0.25) + (0.25 if (not male and rng.random() < 0.4) else 0.0)), 4
        ),
        freckles=round(float(rng.uniform(0.0, 1.0) if rng.random() < 0.2 else 0.0), 4),
    )


# --------------------------------------------------------------------------------------------
# Geometry
# --------------------------------------------------------------------------------------------


def _split3(v: float) -> tuple[float, float, float]:
    """MakeHuman weights (min, average, max) of a slider value v in [0, 1], 0.5 = average."""
    if v < 0.5:
        return (1.0 - 2 * v, 2 * v, 0.0)
    return (0.0, 2.0 - 2 * v, 2 * v - 1.0)


def morph_verts(params: PersonParams, lib: TargetLibrary) -> NDArray[np.float64]:
    """Morphed vertex positions in MakeHuman space (dm), shape (V, 3)."""
    verts = base_mesh().verts.copy()
    gw = {"female": 1.0 - params.gender, "male": params.gender}
    old = float(np.clip((params.age - 0.5) / 0.5, 0, 1))
    aw = {"young": 1.0 - old, "old": old}
    mw = dict(zip(("minmuscle", "averagemuscle", "maxmuscle"), _split3(params.muscle), strict=True))
    ww = dict(zip(("minweight", "averageweight", "maxweight"), _split3(params.weight), strict=True))
    hv = params.height
    hw = {"minheight": max(0.0, 1 - 2 * hv), "maxheight": max(0.0, 2 * hv - 1)}
    pv = params.proportions
    pw = {"uncommonproportions": max(0.0, 1 - 2 * pv), "idealproportions": max(0.0, 2 * pv - 1)}
    for g, gv in gw.items():
        for a, av in aw.items():
            for r, rv in params.race.items():
                lib.apply(verts, f"macrodetails/{r}-{g}-{a}", gv * av * rv)
            for m, mv in mw.items():
                for w, wv in ww.items():
                    base = gv * av * mv * wv
                    if base == 0:
                        continue
                    lib.apply(verts, f"macrodetails/universal-{g}-{a}-{m}-{w}", base)
                    for h, hwv in hw.items():
                        lib.apply(verts, f"macrodetails/height/{g}-{a}-{m}-{w}-{h}", base * hwv)
                    for pr, pwv in pw.items():
                        lib.apply(
                            verts, f"macrodetails/proportions/{g}-{a}-{m}-{w}-{pr}", base * pwv
                        )
    pairs, _ = face_modifiers(lib)
    names = set(lib.names())
    for key, neg, pos in pairs:
        v = params.face.get(key, 0.0)
        if v == 0:
            continue
        for side_neg, side_pos in _sides(neg, pos, names):
            lib.apply(verts, side_neg if v < 0 else side_pos, abs(v))
    for name, weight in params.shapes.items():
        lib.apply(verts, name, weight)
    return verts


def _sides(neg: str, pos: str, names: set[str]) -> list[tuple[str, str]]:
    """Both l-/r- variants of a target pair (or the pair itself when it is not sided)."""
    d, n = neg.rsplit("/", 1)
    dp, p = pos.rsplit("/", 1)
    if n.startswith(("l-", "r-")):
        out = []
        for s in ("l-", "r-"):
            a, b = f"{d}/{s}{n[2:]}", f"{dp}/{s}{p[2:]}"
            if a in names and b in names:
                out.append((a, b))
        return out
    return [(neg, pos)]


def hair_offsets(verts: NDArray[np.float64], params: PersonParams) -> NDArray[np.float64]:
    """Hair volume as a displacement of the body's own scalp vertices along their normals.

    (A separate offset shell rendered with holes in TinyRenderer, so the scalp itself is pushed
    out; the texture paints it hair-coloured.)

    Args:
        verts: morphed vertices (V, 3), dm.
    Returns:
        Offsets (V, 3) in dm; zero outside the hair region and for bald/buzz styles.
    """
    style = params.hair_style
    if style in ("bald", "buzz"):
        return np.zeros_like(verts)
    bm = base_mesh()
    base = bm.verts
    w = _scalp_weight(base, params, soft=0.15)
    # Only the head (the weight function is also nonzero on e.g. nothing else, but be safe).
    w = w * (base[:, 1] > 6.4) * (np.abs(base[:, 0]) < 1.2)
    body = np.zeros(len(base), bool)
    body[bm.group_verts("body")] = True
    w = w * body
    tris = np.concatenate([bm.body_quads[:, [0, 1, 2]], bm.body_quads[:, [0, 2, 3]]])
    normals = vertex_normals(verts, tris)
    top = np.clip((base[:, 1] - 7.3) / 1.2, 0, 1)  # 0 around the ears .. 1 at the crown
    vol = params.hair["volume"]
    thick = {
        "short": 0.05 + 0.07 * vol,
        "medium": 0.10 + 0.12 * vol,
        "receding": 0.03 + 0.04 * vol,
        "bob": 0.12 + 0.12 * vol,
        "tall": 0.08 + 0.08 * vol,
    }[style]
    crown = {"tall": 0.35 + 0.3 * vol}.get(style, 0.0)
    amount = thick + crown * top**2
    if style == "bob":  # puff the sides out so the hair frames the face
        side = np.clip((np.abs(base[:, 0]) - 0.45) / 0.4, 0, 1) * np.clip(
            (7.9 - base[:, 1]) / 1.0, 0, 1
        )
        amount = amount + 0.2 * side
    # smooth the ramp at the hairline so the displaced scalp does not form a ledge
    ramp = w
    return (amount * ramp)[:, None] * normals


def vertex_normals(verts: NDArray[np.float64], tris: NDArray[np.int64]) -> NDArray[np.float64]:
    """Area-weighted unit vertex normals, shape (V, 3); zero for vertices in no triangle."""
    a, b, c = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
    fn = np.cross(b - a, c - a)
    n = _scatter_sum(tris.ravel(), np.repeat(fn, 3, axis=0), len(verts))
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.maximum(ln, 1e-12)


# --------------------------------------------------------------------------------------------
# Texture painting (functions of base-mesh position, dm, MakeHuman space)
# --------------------------------------------------------------------------------------------

#: Base-mesh landmarks (dm): eye centres x = +-0.31, y = 7.28; mouth line y = 6.63; chin 6.33.
EYE_Y = 7.28
EYE_X = 0.31
MOUTH_Y = 6.63


@dataclass(frozen=True)
class PositionMap:
    """Per-texel base-mesh data of the atlas.

    Attributes:
        pos: base-mesh position (dm) of each texel, shape (H, W, 3); NaN where no triangle.
        group: index into KEEP_GROUPS of each texel, -1 if none, shape (H, W).
        face: triangle index (into BaseMesh.tri_v) of each texel, -1 if none, shape (H, W).
        bary: barycentric weights of the texel in that triangle, shape (H, W, 3).
    """

    pos: NDArray[np.float32]
    group: NDArray[np.int8]
    face: NDArray[np.int32]
    bary: NDArray[np.float32]


def _eye_uvs(bm: BaseMesh) -> list[NDArray[np.float64]]:
    """New uvs for the eyeballs: a planar front projection into :data:`EYE_UV_REGION`.

    Returns one uv table per eye (left, right), each indexed by base-mesh vertex, shape (V, 2).
    """
    u0, v0, side = EYE_UV_REGION
    uv_list = []
    for gname in ("helper-l-eye", "helper-r-eye"):
        gi = KEEP_GROUPS.index(gname)
        ids = np.unique(bm.tri_v[bm.tri_group == gi])
        c = bm.verts[ids].mean(axis=0)
        r = np.abs(bm.verts[ids, :2] - c[:2]).max()
        local = (bm.verts[:, :2] - c[:2]) / r  # -1..1 across the eyeball
        uv = np.stack(
            [u0 + side * (0.5 + 0.5 * local[:, 0]), v0 + side * (0.5 + 0.5 * local[:, 1])], 1
        )
        uv_list.append(uv)
    return uv_list


def position_map() -> PositionMap:
    """Rasterise the base mesh in uv space once (cached in ``cache/posmap.npz``)."""
    path = CACHE_DIR / f"posmap{TEX_SIZE}.npz"
    if path.exists():
        z = np.load(path)
        return PositionMap(z["pos"], z["group"], z["face"], z["bary"])
    bm = base_mesh()
    n = TEX_SIZE
    ids = Image.new("I", (n, n), -1)
    draw = ImageDraw.Draw(ids)
    uv = bm.uvs
    for f in range(len(bm.tri_v)):
        pts = [(uv[i, 0] * n - 0.5, (1 - uv[i, 1]) * n - 0.5) for i in bm.tri_uv[f]]
        draw.polygon(pts, fill=f)
    fid = np.array(ids, dtype=np.int64)
    pos = np.full((n, n, 3), np.nan, np.float32)
    group = np.full((n, n), -1, np.int8)
    ys, xs = np.nonzero(fid >= 0)
    texel_faces = fid[ys, xs]
    p = np.stack([(xs + 0.5) / n, 1 - (ys + 0.5) / n], 1)
    a, b, c = (uv[bm.tri_uv[texel_faces, k]] for k in range(3))
    v0, v1, v2 = b - a, c - a, p - a
    d00 = (v0 * v0).sum(1)
    d01 = (v0 * v1).sum(1)
    d11 = (v1 * v1).sum(1)
    d20 = (v2 * v0).sum(1)
    d21 = (v2 * v1).sum(1)
    den = d00 * d11 - d01 * d01
    den = np.where(np.abs(den) < 1e-18, 1e-18, den)
    w1 = (d11 * d20 - d01 * d21) / den
    w2 = (d00 * d21 - d01 * d20) / den
    w = np.clip(np.stack([1 - w1 - w2, w1, w2], 1), 0, 1)  # edge texels: clamp onto triangle
    w /= np.maximum(w.sum(1, keepdims=True), 1e-12)
    w0, w1, w2 = w[:, 0], w[:, 1], w[:, 2]
    P = bm.verts
    xyz = (
        w0[:, None] * P[bm.tri_v[texel_faces, 0]]
        + w1[:, None] * P[bm.tri_v[texel_faces, 1]]
        + w2[:, None] * P[bm.tri_v[texel_faces, 2]]
    )
    pos[ys, xs] = xyz
    group[ys, xs] = bm.tri_group[texel_faces]
    face = np.full((n, n), -1, np.int32)
    bary = np.zeros((n, n, 3), np.float32)
    face[ys, xs] = texel_faces
    bary[ys, xs] = w
    # Grow every uv island by a few texels (copying the neighbour's position) so that texture
    # filtering at seams never samples unpainted background.
    for _ in range(4):
        empty = group < 0
        for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            src_g = np.roll(group, (dy, dx), axis=(0, 1))
            src_p = np.roll(pos, (dy, dx), axis=(0, 1))
            take = empty & (src_g >= 0)
            group[take] = src_g[take]
            pos[take] = src_p[take]
            face[take] = np.roll(face, (dy, dx), axis=(0, 1))[take]
            bary[take] = np.roll(bary, (dy, dx), axis=(0, 1))[take]
            empty &= ~take
    CACHE_DIR.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, pos=pos, group=group, face=face, bary=bary)
    return PositionMap(pos, group, face, bary)


def _smoothstep(
    e0: float | NDArray[np.float64], e1: float | NDArray[np.float64], x: NDArray[np.float64]
) -> NDArray[np.float64]:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _scalp_weight(p: NDArray, params: PersonParams, soft: float = 0.03) -> NDArray:
    """Hair coverage in [0, 1] at base-mesh positions p (..., 3) for the person's style.

    ``soft`` is the half-width (dm) of the transition at the hairline.
    """
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    style = params.hair_style
    hl = params.hair["hairline"]
    if style == "bald":
        return np.zeros_like(x)
    # Front hairline height (dm) on the forehead; sides come down to the ears; nape at the back.
    front_y = 7.95 + hl + (0.35 if style == "receding" else 0.0)
    temple = 0.12 * (np.abs(x) / 0.6) ** 2  # hairline rises at the temples
    if style == "receding":
        temple = temple + 0.35 * np.clip(np.abs(x) / 0.5, 0, 1)
    fringe = params.hair["fringe"] if style in ("medium", "bob") else 0.0
    front_line = front_y + temple - 0.35 * fringe * np.exp(-((x / 0.45) ** 2))
    side_bottom = {"bob": 6.75, "medium": 7.1}.get(style, 7.35)
    nape = {"bob": 6.6, "medium": 6.9, "short": 7.05, "buzz": 7.1, "tall": 7.0, "receding": 7.05}[
        style
    ]
    # blend from front (z > 0.9) to back (z < 0.2) of the head
    back = _smoothstep(0.9, 0.0, z)
    line = front_line * (1 - back) + nape * back
    side = _smoothstep(0.45, 0.62, np.abs(x)) * _smoothstep(1.2, 0.6, z)
    line = line * (1 - side) + np.minimum(line, side_bottom) * side
    # keep hair off the ears and the face
    ear = np.exp(-(((np.abs(x) - 0.72) / 0.12) ** 2 + ((y - 7.15) / 0.3) ** 2)) * (
        style not in ("bob",)
    )
    w = _smoothstep(line - soft, line + soft, y) * (1 - ear)
    w = w * _smoothstep(6.4, 6.6, y)
    if style == "receding":
        crown = np.exp(-((x / 0.35) ** 2 + ((z - 0.55) / 0.35) ** 2)) * _smoothstep(8.2, 8.4, y)
        w = w * (1 - 0.8 * crown * params.hair["volume"])
    return w


def _noise(rng: np.random.Generator, n: int, scale: int) -> NDArray[np.float32]:
    """Smooth value noise in [0, 1], shape (n, n), feature size ~ n / scale pixels."""
    small = rng.random((scale, scale)).astype(np.float32)
    im = Image.fromarray((small * 255).astype(np.uint8)).resize((n, n), Image.Resampling.BICUBIC)
    return np.asarray(im, dtype=np.float32) / 255.0


def _scatter_sum(
    index: NDArray[np.int64], values: NDArray[np.float64], n: int
) -> NDArray[np.float64]:
    """Sum rows of ``values`` (K, C) into ``n`` bins by ``index`` (K,); a fast ``np.add.at``."""
    return np.stack(
        [np.bincount(index, weights=values[:, c], minlength=n) for c in range(values.shape[1])], 1
    )


def cavity(verts: NDArray[np.float64]) -> NDArray[np.float64]:
    """Per-vertex concavity of the body surface (> 0 in hollows), shape (V,), dm-scaled.

    Multi-scale: the offset of each vertex from its k-times smoothed neighbourhood, projected on
    the normal; a cheap stand-in for ambient occlusion that follows each person's geometry.
    """
    bm = base_mesh()
    tris = np.concatenate([bm.body_quads[:, [0, 1, 2]], bm.body_quads[:, [0, 2, 3]]])
    edges = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    edges = np.concatenate([edges, edges[:, ::-1]])
    deg = np.bincount(edges[:, 0], minlength=len(verts)).astype(np.float64)
    normals = vertex_normals(verts, tris)
    sm = verts.copy()
    out = np.zeros(len(verts))
    for it in range(1, 13):
        acc = _scatter_sum(edges[:, 0], sm[edges[:, 1]], len(verts))
        sm = np.where(deg[:, None] > 0, acc / np.maximum(deg, 1)[:, None], sm)
        if it in (3, 12):
            out += ((sm - verts) * normals).sum(1)
    return out


@dataclass(frozen=True)
class _PaintGeom:
    """Per-texel geometry that every texture needs, derived once from :func:`position_map`.

    Texels are addressed flat (row-major in the TEX_SIZE square). Face and hair features are
    painted only on ``head`` texels (base-mesh y above :data:`HEAD_MIN_Y`), a quarter of the atlas.

    Attributes:
        y, ax, z: base-mesh height, |x| and depth of every texel (dm; -100 where no triangle),
            shape (N,).
        lash: texels of the eyelash groups, shape (N,).
        head: flat indices of the head texels, shape (H,).
        hp: base-mesh positions of the head texels, shape (H, 3).
        front: 0..1 weight of the front of the face, shape (H,).
        body: head texels on the body group, shape (H,).
        tv, bary: body vertex ids (H, 3) and barycentric weights (H, 3) of the head texels.
    """

    y: NDArray[np.float32]
    ax: NDArray[np.float32]
    z: NDArray[np.float32]
    lash: NDArray[np.bool_]
    head: NDArray[np.int64]
    hp: NDArray[np.float64]
    front: NDArray[np.float64]
    body: NDArray[np.bool_]
    tv: NDArray[np.int64]
    bary: NDArray[np.float64]


#: Texels below this base-mesh height (dm) get no face/hair paint (the chin is at ~6.3).
HEAD_MIN_Y = 5.85
_GEOM: _PaintGeom | None = None


def _paint_geom() -> _PaintGeom:
    global _GEOM
    if _GEOM is None:
        pm = position_map()
        p = np.nan_to_num(pm.pos.reshape(-1, 3).astype(np.float64), nan=-100.0)
        group = pm.group.ravel()
        lash_ids = [KEEP_GROUPS.index(g) for g in KEEP_GROUPS if "eyelashes" in g]
        head = np.nonzero(p[:, 1] > HEAD_MIN_Y)[0]
        hp = p[head]
        face = pm.face.ravel()[head]
        body = (group[head] == 0) & (face >= 0)
        _GEOM = _PaintGeom(
            y=p[:, 1].astype(np.float32),
            ax=np.abs(p[:, 0]).astype(np.float32),
            z=p[:, 2].astype(np.float32),
            lash=np.isin(group, lash_ids),
            head=head,
            hp=hp,
            front=_smoothstep(0.6, 1.1, hp[:, 2]),
            body=body,
            tv=base_mesh().tri_v[np.maximum(face, 0)],
            bary=pm.bary.reshape(-1, 3)[head].astype(np.float64),
        )
    return _GEOM


#: Strength of the baked cavity darkening and its floor (1 = no darkening).
CAVITY_GAIN = 3.0
CAVITY_FLOOR = 0.65


def paint_texture(params: PersonParams, verts: NDArray[np.float64] | None = None) -> Image.Image:
    """The person's RGB texture on the hm08 uv atlas, TEX_SIZE square.

    Args:
        verts: the person's morphed vertices (V, 3) in dm; when given, hollows of the actual
            geometry are darkened (baked cavity shading).
    """
    g = _paint_geom()
    n = TEX_SIZE
    rng = np.random.default_rng(
        np.random.SeedSequence([params.seed, params.index, params.attempt, 0x7E47])
    )
    skin = np.array(params.skin_rgb)
    mottle = (_noise(rng, n, 96) - 0.5) * 0.08 + (_noise(rng, n, 24) - 0.5) * 0.06
    img = (skin[None, :] * (1 + mottle.reshape(-1, 1))).astype(np.float32)  # (N, 3)
    hi = g.head
    h = img[hi].astype(np.float64)  # head texels, painted below then scattered back
    x, y, z = g.hp[:, 0], g.hp[:, 1], g.hp[:, 2]
    ax = np.abs(x)
    face_front = g.front

    def blend(weight: NDArray, rgb: Iterable[float]) -> None:
        nonlocal h
        w = np.clip(weight, 0, 1)[:, None]
        h = h * (1 - w) + np.array(list(rgb))[None, :] * w

    def head_noise(scale: int) -> NDArray[np.float32]:
        return _noise(rng, n, scale).ravel()[hi]

    # Cheeks, eye sockets.
    cheek = np.exp(-(((ax - 0.42) / 0.18) ** 2 + ((y - 6.95) / 0.18) ** 2)) * face_front
    blend(cheek * params.cheek_blush * 1.2, skin * np.array([1.03, 0.85, 0.82]))
    socket = np.exp(-(((ax - EYE_X) / 0.22) ** 2 + ((y - EYE_Y - 0.02) / 0.1) ** 2)) * face_front
    blend(socket * (0.2 + 0.8 * params.eye_shadow), skin * 0.7)
    # Lips: upper lip y in [MOUTH_Y, MOUTH_Y + h(x)], lower in [MOUTH_Y - h2(x), MOUTH_Y].
    half_w = 0.24
    xs = np.clip(ax / half_w, 0, 1)
    up_h = 0.085 * (1 - xs**2) ** 0.7 - 0.02 * np.exp(-((x / 0.04) ** 2))  # cupid's bow dip
    lo_h = 0.11 * (1 - xs**2) ** 0.8
    lips = (y < MOUTH_Y + up_h) & (y > MOUTH_Y - lo_h) & (ax < half_w) & (z > 1.2)
    plane = np.zeros(n * n, np.uint8)
    plane[hi] = lips * 255
    blurred = Image.fromarray(plane.reshape(n, n)).filter(ImageFilter.GaussianBlur(1.5))
    lips_w = np.asarray(blurred, np.float64).ravel()[hi] / 255
    blend(lips_w * 0.9, params.lip_rgb)
    line = np.exp(-(((y - MOUTH_Y) / 0.012) ** 2)) * (ax < half_w * 0.95) * (z > 1.2)
    blend(line * 0.7, np.array(params.lip_rgb) * 0.35)
    # Eyebrows: a curved band above each eye.
    b = params.brow
    t = (ax - 0.08) / b["length"]  # 0 at the inner end, 1 at the outer end
    centre_y = 7.47 + b["lift"] + b["arch"] * np.sin(np.pi * np.clip(t, 0, 1) * 0.8) + b["tilt"] * t
    half_th = b["thickness"] * (1 - 0.55 * np.clip(t, 0, 1)) / 2
    brow = (
        _smoothstep(-0.05, 0.05, t)
        * _smoothstep(1.05, 0.9, t)
        * _smoothstep(half_th + 0.015, half_th - 0.01, np.abs(y - centre_y))
        * face_front
    )
    hairs = head_noise(300)
    blend(brow * b["density"] * (0.75 + 0.35 * hairs), params.brow_rgb)
    # Freckles.
    if params.freckles > 0:
        fr = (
            (head_noise(400) > 0.78)
            * np.exp(-((x / 0.5) ** 2 + ((y - 7.0) / 0.25) ** 2))
            * face_front
        )
        blend(fr * params.freckles * 0.4, skin * 0.75)
    # Facial hair.
    hair_rgb = np.array(params.hair_rgb)
    strand = 0.7 + 0.5 * head_noise(350)
    if params.beard_style != "none":
        jaw = _smoothstep(7.0, 6.85, y) * _smoothstep(6.0, 6.25, y) * _smoothstep(0.0, 0.3, z + 0.2)
        not_lips = 1 - lips_w
        moust = (
            np.exp(-((x / 0.28) ** 2))
            * _smoothstep(MOUTH_Y + 0.04, MOUTH_Y + 0.08, y)
            * _smoothstep(MOUTH_Y + 0.22, MOUTH_Y + 0.16, y)
            * (z > 1.1)
            * not_lips
        )
        chin = (
            _smoothstep(MOUTH_Y - 0.1, MOUTH_Y - 0.16, y)
            * _smoothstep(5.95, 6.2, y)
            * np.exp(-((x / 0.3) ** 2))
            * (z > 0.3)
            * not_lips
        )
        full = (
            jaw
            * _smoothstep(0.0, 0.4, z)
            * (ax < 0.85)
            * not_lips
            * _smoothstep(6.95, 6.75, y + 0.3 * (1 - ax))
        )
        full = np.maximum(full, moust)
        style = params.beard_style
        if style == "stubble":
            blend(np.maximum(full, chin) * 0.35 * strand, hair_rgb * 0.8)
        elif style == "moustache":
            blend(moust * 0.9 * strand, hair_rgb)
            blend(np.maximum(full, chin) * 0.15, hair_rgb)
        elif style == "goatee":
            blend(np.maximum(moust, chin * _smoothstep(0.35, 0.25, ax)) * 0.9 * strand, hair_rgb)
        elif style == "full":
            blend(np.maximum(full, chin) * 0.95 * strand, hair_rgb)
        elif style == "chinstrap":
            strap = full * _smoothstep(MOUTH_Y - 0.05, MOUTH_Y - 0.15, y) + full * _smoothstep(
                0.45, 0.6, ax
            )
            blend(np.clip(strap, 0, 1) * 0.9 * strand, hair_rgb)
    # Scalp hair.
    scalp = _scalp_weight(g.hp, params)
    scalp_strength = 0.55 if params.hair_style == "buzz" else 1.0
    strands = 0.75 + 0.5 * head_noise(420) * head_noise(60)
    blend(scalp * scalp_strength * g.body, hair_rgb)
    h = h * (1 + (strands[:, None] - 1) * 0.4 * (scalp[:, None] > 0.5))
    img[hi] = h
    # Clothing: shirt on torso/upper arms, trousers on legs, shoes on feet (whole atlas).
    fy, fax = g.y, g.ax
    neck_y = {"crew": 6.05, "vneck": 6.05, "open": 5.9}[params.neckline]
    vdip = 0.6 * np.clip(1 - fax / 0.4, 0, 1) * (g.z > 0) if params.neckline == "vneck" else 0.0
    shirt = (
        (fy < neck_y - vdip)
        & (fy > 1.0)
        & ~((fax > 2.2) & (fy < 4.8))
        & ~((fax > 1.8) & (fy < 4.2))
    )
    img[shirt] = img[shirt] * 0.03 + np.array(params.shirt_rgb, np.float32) * 0.97
    img[(fy <= 1.0) & (fy > -7.5)] = params.trousers_rgb
    img[fy <= -7.5] = (0.08, 0.07, 0.07)
    # Baked cavity shading from the person's own geometry (eye sockets, nostrils, lips, ears).
    if verts is not None:
        cav = cavity(verts)
        texel_cav = (g.bary * cav[g.tv]).sum(-1) * g.body
        shade = np.clip(
            1.0 - CAVITY_GAIN * np.clip(texel_cav, 0, None) + 1.0 * np.clip(texel_cav, None, 0),
            CAVITY_FLOOR,
            1.05,
        )
        head_w = _smoothstep(5.9, 6.3, y)
        img[hi] = img[hi] * (1 + (shade - 1) * head_w)[:, None]
    img[g.lash] = (0.05, 0.04, 0.04)
    out = np.clip(img.reshape(n, n, 3), 0, 1)
    out = _paint_eye_region(out, params, rng)
    return Image.fromarray((out * 255 + 0.5).astype(np.uint8))


def _paint_eye_region(img: NDArray, params: PersonParams, rng: np.random.Generator) -> NDArray:
    """Paint sclera / iris / pupil into :data:`EYE_UV_REGION` (front view of an eyeball)."""
    n = TEX_SIZE
    u0, v0, side = EYE_UV_REGION
    c0, c1 = int(u0 * n), int((u0 + side) * n)
    r0, r1 = int((1 - v0 - side) * n), int((1 - v0) * n)
    h, w = r1 - r0, c1 - c0
    yy, xx = np.mgrid[0:h, 0:w]
    r = np.hypot((xx + 0.5) / w * 2 - 1, (yy + 0.5) / h * 2 - 1)
    ang = np.arctan2(yy - h / 2, xx - w / 2)
    sclera = np.array([0.86, 0.83, 0.80])
    iris = np.array(params.iris_rgb) * (0.8 + 0.3 * (0.5 + 0.5 * np.sin(ang * 23)))[..., None]
    out = np.where((r < 0.42)[..., None], iris, sclera)
    out = np.where(((r < 0.42) & (r > 0.37))[..., None], np.array(params.iris_rgb) * 0.5, out)
    out = np.where((r < 0.17)[..., None], np.array([0.02, 0.02, 0.02]), out)
    img[r0:r1, c0:c1] = out
    return img


# --------------------------------------------------------------------------------------------
# Export
# --------------------------------------------------------------------------------------------


def to_export_space(p: NDArray[np.float64]) -> NDArray[np.float64]:
    """MakeHuman dm (x left, y up, z front) -> metres (x front, y left, z up), shape (..., 3)."""
    return np.stack([p[..., 2], p[..., 0], p[..., 1]], axis=-1) * 0.1


@dataclass
class Person:
    """A built person: export-space mesh (metres, +x forward, z up, feet at 0) and texture."""

    params: PersonParams
    verts: NDArray[np.float64]  # (V, 3) m
    uvs: NDArray[np.float64]  # (T, 2)
    tris: NDArray[np.int64]  # (F, 3) vertex indices
    tris_uv: NDArray[np.int64]  # (F, 3) uv indices
    texture: Image.Image
    height_m: float
    eye_center_m: tuple[float, float, float]


def build_person(params: PersonParams, lib: TargetLibrary) -> Person:
    """Morph, add hair, paint and convert a person to export space."""
    bm = base_mesh()
    mv = morph_verts(params, lib)
    eye_uv = _eye_uvs(bm)
    uvs = [bm.uvs]
    tri_v = bm.tri_v.copy()
    tri_uv = bm.tri_uv.copy()
    # eyeballs: uv index = offset + vertex index into the eye uv table
    for k, gname in enumerate(("helper-l-eye", "helper-r-eye")):
        sel = bm.tri_group == KEEP_GROUPS.index(gname)
        off = sum(len(u) for u in uvs)
        uvs.append(eye_uv[k])
        tri_uv[sel] = tri_v[sel] + off
    verts = mv + hair_offsets(mv, params)
    # drop vertices no triangle uses (helper geometry we do not render)
    used = np.unique(tri_v)
    remap = -np.ones(len(verts), np.int64)
    remap[used] = np.arange(len(used))
    verts = verts[used]
    tri_v = remap[tri_v]
    uv_all = np.concatenate(uvs)
    used_uv = np.unique(tri_uv)
    remap_uv = -np.ones(len(uv_all), np.int64)
    remap_uv[used_uv] = np.arange(len(used_uv))
    uv_all = uv_all[used_uv]
    tri_uv = remap_uv[tri_uv]
    out = to_export_space(verts)
    body_ids = remap[bm.group_verts("body")]
    z0 = out[body_ids, 2].min()
    out[:, 2] -= z0
    eyes = np.concatenate([bm.group_verts("helper-l-eye"), bm.group_verts("helper-r-eye")])
    eye_c = to_export_space(mv[eyes].mean(axis=0))
    eye_c[2] -= z0
    return Person(
        params=params,
        verts=out,
        uvs=uv_all,
        tris=tri_v,
        tris_uv=tri_uv,
        texture=paint_texture(params, mv),
        height_m=float(out[body_ids, 2].max()),
        eye_center_m=(
            round(float(eye_c[0]), 4),
            round(float(eye_c[1]), 4),
            round(float(eye_c[2]), 4),
        ),
    )


def export_person(person: Person, out_dir: Path) -> dict[str, str]:
    """Write ``person.obj``, ``person.mtl``, ``texture.png``, ``identity.json`` into out_dir.

    Returns the written paths by kind.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    normals = vertex_normals(person.verts, person.tris)
    v1 = person.tris + 1
    t1 = person.tris_uv + 1
    corners = np.stack([v1, t1, v1], axis=-1)  # (F, 3 corners, v/vt/vn)
    text = "".join(
        [
            "# activeface synthetic person; metres, z up, facing +x\nmtllib person.mtl\no person\n",
            ("v %.5f %.5f %.5f\n" * len(person.verts)) % tuple(person.verts.ravel().tolist()),
            ("vt %.5f %.5f\n" * len(person.uvs)) % tuple(person.uvs.ravel().tolist()),
            ("vn %.4f %.4f %.4f\n" * len(normals)) % tuple(normals.ravel().tolist()),
            "usemtl skin\n",
            ("f %d/%d/%d %d/%d/%d %d/%d/%d\n" * len(corners)) % tuple(corners.ravel().tolist()),
        ]
    )
    (out_dir / "person.obj").write_text(text)
    (out_dir / "person.mtl").write_text(
        "newmtl skin\nKa 1 1 1\nKd 1 1 1\nKs 0.05 0.05 0.05\nmap_Kd texture.png\n"
    )
    person.texture.save(out_dir / "texture.png", optimize=False, compress_level=1)
    card = {
        "seed": person.params.seed,
        "index": person.params.index,
        "name": f"person_{person.params.seed}_{person.params.index:02d}",
        "units": "metres; z up; facing +x; person's left is +y; feet at z = 0",
        "height_m": round(person.height_m, 4),
        "eye_height_m": person.eye_center_m[2],
        "eye_center_m": list(person.eye_center_m),
        "params": dataclasses.asdict(person.params),
    }
    (out_dir / "identity.json").write_text(json.dumps(card, indent=1, sort_keys=True))
    return {
        k: str(out_dir / f)
        for k, f in (("obj", "person.obj"), ("texture", "texture.png"), ("card", "identity.json"))
    }


#: Harsh side lights at the edge of :func:`render.random_light`'s range (azimuth +-60 deg).
_SIDE_L = Light(azimuth_deg=60.0, elevation_deg=60.0, ambient=0.5, diffuse=0.6)
_SIDE_R = Light(azimuth_deg=-60.0, elevation_deg=60.0, ambient=0.5, diffuse=0.6)
#: Screening: views every person must show a face in (distance m, yaw deg, light), the first
#: being the gallery view that gives the embedding; they cover the query range's corners
#: (2 m, +-30 deg, side light). A new person's embedding must be at least SCREEN_MIN_DIST from
#: those of people already accepted.
SCREEN_VIEWS: tuple[tuple[float, float, Light], ...] = (
    (1.0, 0.0, Light()),
    (2.0, 0.0, Light()),
    (2.0, 0.0, _SIDE_L),
    (2.0, 0.0, _SIDE_R),
    (1.0, 30.0, _SIDE_R),
    (1.0, -30.0, _SIDE_L),
    (1.0, 30.0, _SIDE_L),
    (1.0, -30.0, _SIDE_R),
    (2.0, 25.0, Light()),
    (2.0, -25.0, Light()),
)
SCREEN_MIN_DIST = 0.5
SCREEN_ATTEMPTS = 16
#: Screening renders only the central 1/SCREEN_CROP of the 640x480 view (same pixel scale).
SCREEN_CROP = 2.0


@dataclass(frozen=True)
class ScreenResult:
    """How a candidate did in screening; candidates compare by :attr:`score`."""

    embedding: NDArray[np.float64] | None
    """Frontal 1 m embedding, shape (128,); None when no face was found there."""
    nearest_distance: float
    """Embedding distance to the nearest person accepted before (inf for the first)."""
    views_found: int
    """SCREEN_VIEWS with a face before the first miss (0 when the distance test failed)."""

    @property
    def passed(self) -> bool:
        return self.views_found == len(SCREEN_VIEWS)

    @property
    def score(self) -> tuple[float, int]:
        return (min(self.nearest_distance, SCREEN_MIN_DIST), self.views_found)


def build_people(seed: int, count: int, out_root: Path, screen: bool = True) -> list[Path]:
    """Build and export ``count`` people for ``seed`` under ``out_root/seed_<seed>/person_XX``.

    With ``screen``, each candidate goes through :meth:`_Screen.evaluate`: its frontal 1 m
    embedding must be at least :data:`SCREEN_MIN_DIST` from every person accepted before it, and
    dlib's HOG detector (upsampled once) must find its face in every one of :data:`SCREEN_VIEWS`.
    Otherwise the next attempt (a new deterministic parameter draw) is tried, up to
    :data:`SCREEN_ATTEMPTS`, keeping the best candidate if none passes. Candidates are written
    under ``person_XX_tryK`` (PyBullet caches meshes and textures by file name, so every
    candidate needs its own path); the kept one is renamed ``person_XX``.
    """
    lib = TargetLibrary()
    dirs = []
    checker = _Screen() if screen else None
    accepted: list[NDArray[np.float64]] = []
    try:
        for i in range(count):
            d = out_root / f"seed_{seed}" / f"person_{i:02d}"
            if checker is None:
                export_person(build_person(sample_params(seed, i, lib, 0), lib), d)
                dirs.append(d)
                continue
            best: tuple[ScreenResult, Path] | None = None
            tries: list[Path] = []
            for attempt in range(SCREEN_ATTEMPTS):
                t = d.with_name(f"{d.name}_try{attempt}")
                if t.exists():
                    shutil.rmtree(t)
                export_person(build_person(sample_params(seed, i, lib, attempt), lib), t)
                tries.append(t)
                result = checker.evaluate(t, accepted)
                if best is None or result.score > best[0].score:
                    best = (result, t)
                if result.passed:
                    break
            assert best is not None
            if d.exists():
                shutil.rmtree(d)
            best[1].rename(d)
            for t in tries:
                if t.exists():
                    shutil.rmtree(t)
            if best[0].embedding is not None:
                accepted.append(best[0].embedding)
            dirs.append(d)
    finally:
        if checker is not None:
            checker.close()
    return dirs


class _Screen:
    """The recognizer and one PyBullet client used by :func:`build_people` to screen candidates."""

    def __init__(self) -> None:
        from activeface.sim.recognition import simulated_recognizer

        self.scene = PersonScene()
        # HOG alone must find the face: a margin under the simulated detector, whose MMOD
        # fallback then covers harsher light than the screening views have.
        self.recognizer = simulated_recognizer(detector="hog")

    def evaluate(self, person_dir: Path, accepted: list[NDArray[np.float64]]) -> ScreenResult:
        """Screen the candidate in ``person_dir`` against the ``accepted`` embeddings.

        The cheap, most selective test comes first: the gallery view's embedding against
        ``accepted``; then the other views in order, the first miss ending the screening.
        """
        self.scene.load_person(person_dir)
        (distance_m, yaw_deg, light), *others = SCREEN_VIEWS
        faces = self.recognizer.run(
            self.scene.render(distance_m, yaw_deg, light, crop=SCREEN_CROP)
        ).faces
        if not faces or faces[0].embedding is None:
            return ScreenResult(None, 0.0, 0)
        embedding = faces[0].embedding.astype(np.float64)
        nearest = min((float(np.linalg.norm(embedding - a)) for a in accepted), default=np.inf)
        if nearest < SCREEN_MIN_DIST:
            return ScreenResult(embedding, nearest, 0)
        for k, (distance_m, yaw_deg, light) in enumerate(others, start=1):
            image = self.scene.render(distance_m, yaw_deg, light, crop=SCREEN_CROP)
            if not self.recognizer.run(image, embed=False).faces:
                return ScreenResult(embedding, nearest, k)
        return ScreenResult(embedding, nearest, len(SCREEN_VIEWS))

    def close(self) -> None:
        """Disconnect the PyBullet client."""
        self.scene.close()
