"""Scenes composed from the shipped photos: their faces scaled to a given height and pasted on
backgrounds, for the recall and group tests (tests/server/test_face_sizes.py)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageOps

from activeface.samples import load_photo

#: MMOD's box (x1, y1, x2, y2; px, x2/y2 exclusive) around each shipped photo's face at the
#: photo's own size (measured; the recall test checks it): "a face of N px" is this box's height
#: scaled to N.
PHOTO_FACE_BOX = {"grace_hopper": (191, 146, 356, 311), "eileen_collins": (129, 67, 225, 163)}


@dataclass(frozen=True)
class PastedFace:
    """Where a photo went: its person and the face's expected box (x1, y1, x2, y2) in pixels."""

    person: str
    box: tuple[float, float, float, float]

    def holds(self, box: tuple[int, int, int, int]) -> bool:
        """Whether a detected ``box`` is this face: its centre inside the expected box, and its
        height within half to twice the expected one."""
        x1, y1, x2, y2 = self.box
        centre_x, centre_y = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
        ratio = (box[3] - box[1]) / (y2 - y1)
        return x1 <= centre_x <= x2 and y1 <= centre_y <= y2 and 0.5 <= ratio <= 2.0


def background(width: int, height: int, seed: int, cell_px: int = 16) -> Image.Image:
    """Smooth colour noise: random colours every ``cell_px`` pixels, bicubically interpolated."""
    rng = np.random.default_rng(seed)
    cells = rng.integers(40, 216, size=(height // cell_px + 1, width // cell_px + 1, 3))
    small = Image.fromarray(cells.astype(np.uint8))
    return small.resize((width, height), Image.Resampling.BICUBIC)


def paste_face(
    canvas: Image.Image,
    person: str,
    face_px: float,
    centre: tuple[float, float],
    mirrored: bool = False,
) -> PastedFace:
    """Paste ``person``'s photo (mirrored if asked) on ``canvas``, scaled so its face is
    ``face_px`` tall and centred at ``centre`` (px; the photo is cut at the canvas' edges); the
    face's expected box comes back."""
    x1, y1, x2, y2 = PHOTO_FACE_BOX[person]
    scale = face_px / (y2 - y1)
    photo = load_photo(person)
    size = (round(photo.width * scale), round(photo.height * scale))
    scaled = photo.resize(size, Image.Resampling.LANCZOS)
    if mirrored:
        scaled = ImageOps.mirror(scaled)
        x1, x2 = photo.width - x2, photo.width - x1
    face_x, face_y = (x1 + x2) / 2 * scale, (y1 + y2) / 2 * scale
    left, top = round(centre[0] - face_x), round(centre[1] - face_y)
    canvas.paste(scaled, (left, top))
    return PastedFace(
        person, (left + x1 * scale, top + y1 * scale, left + x2 * scale, top + y2 * scale)
    )
