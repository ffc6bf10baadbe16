"""The morphed mesh: base mesh plus weighted targets, hair offsets, normals (MakeHuman dm)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from activeface.sim.humans.mesh import TargetLibrary, base_mesh, face_modifiers
from activeface.sim.humans.parameters import PersonParams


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
    w = scalp_weight(base, params, soft=0.15)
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
    n = scatter_sum(tris.ravel(), np.repeat(fn, 3, axis=0), len(verts))
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.maximum(ln, 1e-12)


def smoothstep(
    e0: float | NDArray[np.float64], e1: float | NDArray[np.float64], x: NDArray[np.float64]
) -> NDArray[np.float64]:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def scalp_weight(p: NDArray, params: PersonParams, soft: float = 0.03) -> NDArray:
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
    back = smoothstep(0.9, 0.0, z)
    line = front_line * (1 - back) + nape * back
    side = smoothstep(0.45, 0.62, np.abs(x)) * smoothstep(1.2, 0.6, z)
    line = line * (1 - side) + np.minimum(line, side_bottom) * side
    # keep hair off the ears and the face
    ear = np.exp(-(((np.abs(x) - 0.72) / 0.12) ** 2 + ((y - 7.15) / 0.3) ** 2)) * (
        style not in ("bob",)
    )
    w = smoothstep(line - soft, line + soft, y) * (1 - ear)
    w = w * smoothstep(6.4, 6.6, y)
    if style == "receding":
        crown = np.exp(-((x / 0.35) ** 2 + ((z - 0.55) / 0.35) ** 2)) * smoothstep(8.2, 8.4, y)
        w = w * (1 - 0.8 * crown * params.hair["volume"])
    return w


def scatter_sum(
    index: NDArray[np.int64], values: NDArray[np.float64], n: int
) -> NDArray[np.float64]:
    """Sum rows of ``values`` (K, C) into ``n`` bins by ``index`` (K,); a fast ``np.add.at``."""
    return np.stack(
        [np.bincount(index, weights=values[:, c], minlength=n) for c in range(values.shape[1])], 1
    )
