"""The committed video of the robot tests (tests/robot_video.py) is the simulator's render."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from robot_video import VIDEO_PATH, render_person_video


def _frames(path: Path) -> list[np.ndarray]:
    import cv2

    capture = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame.astype(np.int16))
    capture.release()
    return frames


@pytest.mark.slow
def test_the_committed_video_is_the_simulators_render(people: list[Path], tmp_path: Path) -> None:
    rendered_path = tmp_path / "person_video.avi"
    render_person_video(people[0], rendered_path)
    committed, rendered = _frames(VIDEO_PATH), _frames(rendered_path)
    assert len(committed) == len(rendered) == 12
    for index, (a, b) in enumerate(zip(committed, rendered, strict=True)):
        assert a.shape == b.shape == (480, 640, 3)
        # The same scene through the same codec: equal up to a few levels (another machine's
        # renderer, OpenCV or mesh may differ in the last bits); another pose differs by tens.
        assert float(np.abs(a - b).mean()) < 3.0, index
    assert float(np.abs(committed[0] - committed[5]).mean()) > 3.0
