"""docs/architecture: every module the picture's source names exists (the picture cannot drift
into naming files that were moved or removed), and the rendered picture is there."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SOURCE = REPO / "docs" / "architecture" / "architecture.dot"
COMPONENTS = ("activeface", "client", "robots", "server", "sim", "training")


def test_every_module_the_picture_names_exists() -> None:
    text = SOURCE.read_text().replace("\\n", " ")
    named = set(re.findall(r"[\w/]+\.py|\b\w+/(?=[\s\"])", text))
    assert len(named) > 20
    paths = {p.relative_to(REPO).as_posix() for c in COMPONENTS for p in (REPO / c).rglob("*")}
    paths |= {*COMPONENTS, "models", "deploy"}
    for name in named:
        name = name.rstrip("/")
        assert name in paths or any(p.endswith("/" + name) for p in paths), name
    assert (SOURCE.parent / "architecture.png").read_bytes()[:4] == b"\x89PNG"
