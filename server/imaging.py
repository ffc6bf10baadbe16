"""Decoding uploaded images into RGB arrays, with the service's format and size limits."""

from __future__ import annotations

import io
import math
import warnings
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
from numpy.typing import NDArray
from PIL import Image, UnidentifiedImageError

from activeface.server.errors import ImageTooLarge, UndecodableImage, UnsupportedMediaType

#: MIME type -> Pillow format name, for the formats the service accepts.
SUPPORTED_TYPES: dict[str, str] = {"image/jpeg": "JPEG", "image/png": "PNG", "image/webp": "WEBP"}

# Magic numbers of image formats we recognise but refuse, so they get 415 rather than 422.
_REFUSED_MAGIC: dict[bytes, str] = {
    b"GIF87a": "image/gif",
    b"GIF89a": "image/gif",
    b"BM": "image/bmp",
    b"II*\x00": "image/tiff",
    b"MM\x00*": "image/tiff",
}

RgbImage = NDArray[np.uint8]
"""A decoded image: uint8, shape (height, width, 3), RGB, C-contiguous."""


def sniff_type(data: bytes) -> str | None:
    """MIME type of ``data`` from its magic number, or None when it is no known image format."""
    if data.startswith(b"\xff\xd8\xff"):
        return "image/jpeg"
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        return "image/png"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "image/webp"
    for magic, mime in _REFUSED_MAGIC.items():
        if data.startswith(magic):
            return mime
    return None


def check_declared_type(content_type: str | None) -> None:
    """Refuse a request whose declared ``Content-Type`` is not a supported image type (415)."""
    mime = (content_type or "").split(";", 1)[0].strip().lower()
    if mime not in SUPPORTED_TYPES:
        supported = ", ".join(SUPPORTED_TYPES)
        raise UnsupportedMediaType(
            f"content type {mime or '(none)'!r} is not supported; send one of {supported}"
        )


def probe_image(data: bytes, max_pixels: int) -> tuple[int, int]:
    """(width, height) of an image from its header, before any pixel is decoded.

    Raises the errors of :func:`decode_image` that its header shows.
    """
    with _opened(data, max_pixels) as opened:
        return opened.size


def decode_image(data: bytes, max_pixels: int) -> RgbImage:
    """Decode JPEG/PNG/WebP bytes into an RGB uint8 array, applying EXIF orientation.

    Raises:
        UnsupportedMediaType: another image format (GIF, BMP, TIFF...).
        ImageTooLarge: more than ``max_pixels`` pixels (checked before pixels are decoded).
        UndecodableImage: empty, truncated or corrupt data, or zero-sized images.
    """
    with _opened(data, max_pixels) as opened:
        try:
            opened.load()
            rgb = _to_rgb(_upright(opened))
        except (OSError, ValueError, SyntaxError) as error:
            raise UndecodableImage(f"the image could not be decoded: {error}") from None
    return np.ascontiguousarray(np.asarray(rgb, dtype=np.uint8))


@contextmanager
def _opened(data: bytes, max_pixels: int) -> Iterator[Image.Image]:
    """The image opened (its header read, its size checked), closed again on exit."""
    if not data:
        raise UndecodableImage("the image is empty")
    mime = sniff_type(data)
    if mime is None:
        raise UndecodableImage("the data is not a JPEG, PNG or WebP image")
    if mime not in SUPPORTED_TYPES:
        raise UnsupportedMediaType(f"{mime} images are not supported; send JPEG, PNG or WebP")
    try:
        with warnings.catch_warnings():
            # Our own pixel limit below replaces Pillow's decompression-bomb warning.
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            opened = Image.open(io.BytesIO(data), formats=[SUPPORTED_TYPES[mime]])
    except Image.DecompressionBombError:
        # Pillow refuses far larger images at open; its message names its own limit, not ours.
        raise ImageTooLarge(f"the image has more pixels than the limit of {max_pixels}") from None
    except UnidentifiedImageError:
        # Pillow's message names the in-memory buffer object (an address): say what we know.
        raise UndecodableImage(f"the data is not a valid {mime} image") from None
    except (OSError, ValueError, SyntaxError) as error:
        raise UndecodableImage(f"the image could not be decoded: {error}") from None
    with opened:
        width, height = opened.size
        if width * height > max_pixels:
            raise ImageTooLarge(
                f"the image has {width}x{height} = {width * height} pixels; "
                f"the limit is {max_pixels}"
            )
        if width == 0 or height == 0:
            raise UndecodableImage(f"the image has no pixels ({width}x{height})")
        yield opened


def size_within(width: int, height: int, max_pixels: int) -> tuple[int, int]:
    """``width`` x ``height`` scaled down, aspect kept, to at most ``max_pixels`` pixels
    (unchanged when it already fits)."""
    if width * height <= max_pixels:
        return width, height
    scale = math.sqrt(max_pixels / (width * height))
    return max(1, math.floor(width * scale)), max(1, math.floor(height * scale))


def detection_copy(image: RgbImage, max_pixels: int) -> RgbImage:
    """``image`` itself when it has at most ``max_pixels`` pixels; else an antialiased
    (bilinear) copy of :func:`size_within`."""
    height, width = image.shape[:2]
    size = size_within(width, height, max_pixels)
    if size == (width, height):
        return image
    small = Image.fromarray(image).resize(size, Image.Resampling.BILINEAR, reducing_gap=2.0)
    return np.ascontiguousarray(np.asarray(small, dtype=np.uint8))


# EXIF orientation (tag 0x0112) -> the transposition that shows the image upright.
_ORIENTATION_TAG = 0x0112
_UPRIGHT: dict[int, Image.Transpose] = {
    2: Image.Transpose.FLIP_LEFT_RIGHT,
    3: Image.Transpose.ROTATE_180,
    4: Image.Transpose.FLIP_TOP_BOTTOM,
    5: Image.Transpose.TRANSPOSE,
    6: Image.Transpose.ROTATE_270,
    7: Image.Transpose.TRANSVERSE,
    8: Image.Transpose.ROTATE_90,
}


def _upright(image: Image.Image) -> Image.Image:
    """``image`` turned as its EXIF orientation says; unchanged without a usable orientation.

    Only the pixels are transposed: Pillow's ``ImageOps.exif_transpose`` also rewrites the EXIF
    block, which raises TypeError/struct.error on corrupt tags (found by fuzzing uploads).
    """
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # Pillow warns about every corrupt EXIF tag
            orientation = image.getexif().get(_ORIENTATION_TAG)
    except Exception:
        # Metadata is optional: a corrupt EXIF block must not make readable pixels fail.
        return image
    method = _UPRIGHT.get(orientation) if isinstance(orientation, int) else None
    return image.transpose(method) if method is not None else image


def _to_rgb(image: Image.Image) -> Image.Image:
    """Convert any Pillow mode (L, LA, P, RGBA, I;16, CMYK...) to 8-bit RGB."""
    if image.mode in ("I;16", "I;16B", "I;16L", "I"):
        # 16/32-bit grayscale: keep the top 8 bits instead of Pillow's clipping conversion.
        array = np.asarray(image, dtype=np.uint32)
        shift = 8 if image.mode.startswith("I;16") or array.max() < 65536 else 24
        image = Image.fromarray((array >> shift).astype(np.uint8), mode="L")
    if image.mode in ("RGBA", "LA", "PA") or (image.mode == "P" and "transparency" in image.info):
        # Composite transparency on white, as a viewer shows it.
        rgba = image.convert("RGBA")
        background = Image.new("RGBA", rgba.size, (255, 255, 255, 255))
        image = Image.alpha_composite(background, rgba)
    return image.convert("RGB")
