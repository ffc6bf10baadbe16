"""The skin, hair, brow and eye texture, painted as a function of each texel's position on the
*unmorphed* base mesh (dm, MakeHuman space), so that paint follows the morph."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageDraw, ImageFilter

from activeface.sim.humans.mesh import (
    CACHE_DIR,
    EYE_UV_REGION,
    KEEP_GROUPS,
    TEX_SIZE,
    BaseMesh,
    base_mesh,
)
from activeface.sim.humans.morphing import scalp_weight, scatter_sum, smoothstep, vertex_normals
from activeface.sim.humans.parameters import PersonParams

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


def eye_uvs(bm: BaseMesh) -> list[NDArray[np.float64]]:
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


def _noise(rng: np.random.Generator, n: int, scale: int) -> NDArray[np.float32]:
    """Smooth value noise in [0, 1], shape (n, n), feature size ~ n / scale pixels."""
    small = rng.random((scale, scale)).astype(np.float32)
    im = Image.fromarray((small * 255).astype(np.uint8)).resize((n, n), Image.Resampling.BICUBIC)
    return np.asarray(im, dtype=np.float32) / 255.0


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
        acc = scatter_sum(edges[:, 0], sm[edges[:, 1]], len(verts))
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
            front=smoothstep(0.6, 1.1, hp[:, 2]),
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
    center_y = 7.47 + b["lift"] + b["arch"] * np.sin(np.pi * np.clip(t, 0, 1) * 0.8) + b["tilt"] * t
    half_th = b["thickness"] * (1 - 0.55 * np.clip(t, 0, 1)) / 2
    brow = (
        smoothstep(-0.05, 0.05, t)
        * smoothstep(1.05, 0.9, t)
        * smoothstep(half_th + 0.015, half_th - 0.01, np.abs(y - center_y))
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
        jaw = smoothstep(7.0, 6.85, y) * smoothstep(6.0, 6.25, y) * smoothstep(0.0, 0.3, z + 0.2)
        not_lips = 1 - lips_w
        moust = (
            np.exp(-((x / 0.28) ** 2))
            * smoothstep(MOUTH_Y + 0.04, MOUTH_Y + 0.08, y)
            * smoothstep(MOUTH_Y + 0.22, MOUTH_Y + 0.16, y)
            * (z > 1.1)
            * not_lips
        )
        chin = (
            smoothstep(MOUTH_Y - 0.1, MOUTH_Y - 0.16, y)
            * smoothstep(5.95, 6.2, y)
            * np.exp(-((x / 0.3) ** 2))
            * (z > 0.3)
            * not_lips
        )
        full = (
            jaw
            * smoothstep(0.0, 0.4, z)
            * (ax < 0.85)
            * not_lips
            * smoothstep(6.95, 6.75, y + 0.3 * (1 - ax))
        )
        full = np.maximum(full, moust)
        style = params.beard_style
        if style == "stubble":
            blend(np.maximum(full, chin) * 0.35 * strand, hair_rgb * 0.8)
        elif style == "moustache":
            blend(moust * 0.9 * strand, hair_rgb)
            blend(np.maximum(full, chin) * 0.15, hair_rgb)
        elif style == "goatee":
            blend(np.maximum(moust, chin * smoothstep(0.35, 0.25, ax)) * 0.9 * strand, hair_rgb)
        elif style == "full":
            blend(np.maximum(full, chin) * 0.95 * strand, hair_rgb)
        elif style == "chinstrap":
            strap = full * smoothstep(MOUTH_Y - 0.05, MOUTH_Y - 0.15, y) + full * smoothstep(
                0.45, 0.6, ax
            )
            blend(np.clip(strap, 0, 1) * 0.9 * strand, hair_rgb)
    # Scalp hair.
    scalp = scalp_weight(g.hp, params)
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
        head_w = smoothstep(5.9, 6.3, y)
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
