"""Decoding uploads: every supported mode becomes RGB; bad input gets a typed error."""

from __future__ import annotations

import numpy as np
import pytest
from crafted_images import encode, png_declaring
from PIL import Image

from activeface.server.errors import ImageTooLarge, UndecodableImage, UnsupportedMediaType
from activeface.server.imaging import check_declared_type, decode_image, sniff_type

LIMIT = 40_000_000


@pytest.mark.parametrize("fmt", ["JPEG", "PNG", "WEBP"])
def test_supported_formats_decode_to_rgb(fmt: str) -> None:
    image = Image.new("RGB", (31, 17), (200, 30, 60))
    decoded = decode_image(encode(image, fmt, quality=95), LIMIT)
    assert decoded.shape == (17, 31, 3)
    assert decoded.dtype == np.uint8
    assert decoded.flags["C_CONTIGUOUS"]
    assert abs(int(decoded[8, 15, 0]) - 200) < 8


def test_grayscale_becomes_three_equal_channels() -> None:
    decoded = decode_image(encode(Image.new("L", (8, 8), 77), "PNG"), LIMIT)
    assert decoded.shape == (8, 8, 3)
    assert (decoded == 77).all()


def test_rgba_is_composited_on_white() -> None:
    transparent = Image.new("RGBA", (4, 4), (0, 0, 0, 0))
    assert (decode_image(encode(transparent, "PNG"), LIMIT) == 255).all()


def test_sixteen_bit_png_keeps_the_top_byte() -> None:
    array = np.full((5, 5), 0x8040, dtype=np.uint16)
    decoded = decode_image(encode(Image.fromarray(array), "PNG"), LIMIT)
    assert (decoded == 0x80).all()


def test_exif_orientation_is_applied() -> None:
    image = Image.new("RGB", (40, 20), (0, 255, 0))
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 degrees clockwise to display
    decoded = decode_image(encode(image, "JPEG", exif=exif.tobytes()), LIMIT)
    assert decoded.shape[:2] == (40, 20)


def test_pixel_limit_is_checked_before_decoding() -> None:
    with pytest.raises(ImageTooLarge):
        decode_image(png_declaring(100_000, 100_000), LIMIT)


def test_image_just_over_a_small_limit_is_refused() -> None:
    data = encode(Image.new("RGB", (101, 100)), "PNG")
    with pytest.raises(ImageTooLarge):
        decode_image(data, 10_000)
    assert decode_image(data, 10_100).shape == (100, 101, 3)


def test_zero_sized_image_is_undecodable() -> None:
    with pytest.raises(UndecodableImage):
        decode_image(png_declaring(0, 0), LIMIT)


def test_truncated_jpeg_is_undecodable() -> None:
    data = encode(Image.new("RGB", (64, 64), (10, 20, 30)), "JPEG")
    with pytest.raises(UndecodableImage):
        decode_image(data[: len(data) // 2], LIMIT)


@pytest.mark.parametrize("data", [b"", b"not an image at all", bytes(range(256)) * 4])
def test_garbage_is_undecodable(data: bytes) -> None:
    with pytest.raises(UndecodableImage):
        decode_image(data, LIMIT)


@pytest.mark.parametrize("fmt", ["GIF", "BMP", "TIFF"])
def test_other_image_formats_are_unsupported(fmt: str) -> None:
    with pytest.raises(UnsupportedMediaType):
        decode_image(encode(Image.new("RGB", (8, 8)), fmt), LIMIT)


def test_declared_type_must_be_a_supported_image_type() -> None:
    check_declared_type("image/jpeg")
    check_declared_type("image/png; charset=binary")
    for declared in ("text/plain", "image/gif", "", None):
        with pytest.raises(UnsupportedMediaType):
            check_declared_type(declared)


def test_sniffing_names_formats_by_magic_number() -> None:
    assert sniff_type(encode(Image.new("RGB", (2, 2)), "WEBP")) == "image/webp"
    assert sniff_type(b"GIF89a....") == "image/gif"
    assert sniff_type(b"hello") is None
