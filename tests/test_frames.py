"""The observation resize: exact area means, the same bytes for the env and the edge."""

from __future__ import annotations

import numpy as np
import pytest

from activeface.frames import resize_frame


def area_means(image: np.ndarray, width_px: int, height_px: int) -> np.ndarray:
    """Each output pixel's mean over the input area it covers, in float64, rounded half up."""

    def coverage(size_in: int, size_out: int) -> np.ndarray:
        scale = size_in / size_out
        starts = np.arange(size_out)[:, None] * scale
        pixels = np.arange(size_in)[None, :]
        overlap = np.minimum(starts + scale, pixels + 1) - np.maximum(starts, pixels)
        return np.clip(overlap, 0, None) / scale

    rows, columns = coverage(image.shape[0], height_px), coverage(image.shape[1], width_px)
    means = np.einsum("oh,hwc,pw->opc", rows, image.astype(np.float64), columns, optimize=True)
    return np.floor(means + 0.5 + 1e-9)


@pytest.mark.parametrize(
    ("shape", "size"),
    [
        ((300, 400, 3), (160, 120)),  # the policy camera to the policy input
        ((768, 1024, 3), (160, 120)),  # the recognition camera
        ((1080, 1920, 3), (160, 120)),
        ((301, 401, 3), (160, 120)),  # no common block: one block a row
        ((120, 160, 3), (400, 300)),  # enlarging
        ((5, 7, 1), (3, 2)),
    ],
)
def test_area_resize_is_the_exact_mean_of_each_covered_area(
    shape: tuple[int, int, int], size: tuple[int, int]
) -> None:
    for seed in range(3):
        image = np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)
        resized = resize_frame(image, *size)
        assert resized.dtype == np.uint8 and resized.shape == (size[1], size[0], shape[2])
        assert np.array_equal(resized, area_means(image, *size))


def test_flat_frames_stay_flat_and_the_right_size_is_returned_as_is() -> None:
    for level in (0, 1, 128, 254, 255):
        flat = np.full((300, 400, 3), level, np.uint8)
        assert np.all(resize_frame(flat, 160, 120) == level)
    frame = np.zeros((120, 160, 3), np.uint8)
    assert resize_frame(frame, 160, 120) is frame


def test_the_bilinear_resize_of_the_first_setup1_policy_is_still_pillows() -> None:
    from PIL import Image

    image = np.random.default_rng(0).integers(0, 256, (300, 400, 3), dtype=np.uint8)
    expected = np.asarray(Image.fromarray(image).resize((160, 120), Image.Resampling.BILINEAR))
    assert np.array_equal(resize_frame(image, 160, 120, "pillow-bilinear"), expected)
    assert not np.array_equal(resize_frame(image, 160, 120), expected)


def test_bad_frames_and_sizes_are_refused() -> None:
    frame = np.zeros((300, 400, 3), np.uint8)
    with pytest.raises(ValueError, match="uint8"):
        resize_frame(frame.astype(np.float32), 160, 120)
    with pytest.raises(ValueError, match="uint8"):
        resize_frame(frame[..., 0], 160, 120)
    with pytest.raises(ValueError, match="resize to"):
        resize_frame(frame, 0, 120)
    with pytest.raises(ValueError, match="unknown resize"):
        resize_frame(frame, 160, 120, "bicubic")  # type: ignore[arg-type]
