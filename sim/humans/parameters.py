"""A person's parameters (:class:`PersonParams`), drawn deterministically from a seed."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from activeface.sim.humans.mesh import (
    FACE_SPREAD,
    TARGET_CLIP,
    TargetLibrary,
    face_modifiers,
    target_spread,
)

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
HAIR_COLORS = {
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
IRIS_COLORS = {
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
        s = FACE_SPREAD * target_spread(key)
        if s > 0:
            lim = next((v for k, v in TARGET_CLIP.items() if key.startswith(k)), 1.0)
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
        opts = list(HAIR_COLORS)[:7]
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
        np.array(HAIR_COLORS[hair_colour]) * rng.uniform(0.85, 1.15) * (1 + rng.normal(0, 0.02, 3))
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
    iris_opts = list(IRIS_COLORS)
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
        else np.array(HAIR_COLORS["grey"]) * 0.7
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
        iris_rgb=_rgb(np.array(IRIS_COLORS[iris_colour]) * (1 + rng.normal(0, 0.08, 3))),
        shirt_rgb=_rgb(rng.uniform(0.05, 0.9, 3)),
        trousers_rgb=_rgb(rng.uniform(0.05, 0.5, 3)),
        neckline=["crew", "vneck", "open"][int(rng.integers(3))],
        eye_shadow=round(
            float(rng.uniform(0.0, 0.25) + (0.25 if (not male and rng.random() < 0.4) else 0.0)), 4
        ),
        freckles=round(float(rng.uniform(0.0, 1.0) if rng.random() < 0.2 else 0.0), 4),
    )
