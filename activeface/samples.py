"""Shipped public-domain sample photos, and the derived images the demo and benchmarks use.

See ``activeface/data/photos/README.md`` for the photos' sources and licences.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageEnhance, ImageOps

PHOTOS_DIR = Path(__file__).parent / "data" / "photos"
PHOTOS = {"grace_hopper": "grace_hopper.jpg", "eileen_collins": "astronaut.jpg"}
"""Person -> file. Each photo holds one real face."""


def photo_path(person: str) -> Path:
    if person not in PHOTOS:
        raise KeyError(f"no sample photo of {person!r}; choose from {sorted(PHOTOS)}")
    return PHOTOS_DIR / PHOTOS[person]


def load_photo(person: str) -> Image.Image:
    return Image.open(photo_path(person)).convert("RGB")


def framed(photo: Image.Image, width: int, height: int, fill: int = 128) -> Image.Image:
    """``photo`` scaled to fit ``width`` x ``height`` and centred on a grey canvas."""
    scale = min(width / photo.width, height / photo.height)
    resized = photo.resize((round(photo.width * scale), round(photo.height * scale)))
    canvas = Image.new("RGB", (width, height), (fill, fill, fill))
    canvas.paste(resized, ((width - resized.width) // 2, (height - resized.height) // 2))
    return canvas


def variant(photo: Image.Image) -> Image.Image:
    """Another image of the same face: re-framed, mirrored, tilted 8 degrees and relit."""
    width, height = photo.size
    cropped = photo.crop((width // 12, 0, width - width // 20, height - height // 10))
    scaled = cropped.resize((round(cropped.width * 1.25), round(cropped.height * 1.25)))
    tilted = ImageOps.mirror(scaled).rotate(
        8, resample=Image.Resampling.BICUBIC, fillcolor=(90, 90, 90)
    )
    relit = ImageEnhance.Contrast(ImageEnhance.Brightness(tilted).enhance(1.15)).enhance(0.85)
    return relit


def to_jpeg(image: Image.Image, quality: int = 90) -> bytes:
    buffer = io.BytesIO()
    image.save(buffer, format="JPEG", quality=quality)
    return buffer.getvalue()


def to_array(image: Image.Image) -> NDArray[np.uint8]:
    return np.ascontiguousarray(np.asarray(image.convert("RGB"), dtype=np.uint8))
