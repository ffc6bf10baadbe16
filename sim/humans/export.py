"""A built person in export space (metres, +x forward, z up) and its files: person.obj,
texture.png, identity.json."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from PIL import Image

from activeface.sim.humans.mesh import KEEP_GROUPS, TargetLibrary, base_mesh
from activeface.sim.humans.morphing import hair_offsets, morph_verts, vertex_normals
from activeface.sim.humans.parameters import PersonParams
from activeface.sim.humans.texture import eye_uvs, paint_texture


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
    eye_uv = eye_uvs(bm)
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
