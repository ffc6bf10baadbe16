"""The video the end-to-end robot test flies: a simulated person, rendered by the simulator.

``tests/data/person_video.avi`` (640x480 MJPG, 12 frames at 4 fps): person 0 of the ``people``
fixture (seed 7, tests/conftest.py) seen by the recognition camera as the drone comes from 3 m to
2.5 m in front of them, then circles to its left. It is committed so that the robot tests run
on Pythons without the simulator (PyBullet, torch); ``tests/sim/test_robot_video.py`` renders it
again and checks that the file is that render. Rebuild it after a change to the simulator with
``.venv/bin/python -P tests/robot_video.py`` (it builds the people first, ~1 min).
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

VIDEO_PATH = Path(__file__).parent / "data" / "person_video.avi"
VIDEO_FPS = 4.0
VIDEO_SIZE_PX = (640, 480)
PEOPLE_SEED = 7  # the people fixture's


def render_person_video(person_dir: Path, path: Path) -> None:
    """Write the video of ``person_dir`` to ``path`` (PyBullet renders, OpenCV's VideoWriter)."""
    import cv2

    from activeface.sim.person_scene import Light
    from activeface.sim.settings import WorldConfig
    from activeface.sim.world import GridPose, Scene, World

    poses = [GridPose(30 - step, 0) for step in range(6)] + [GridPose(25, -k) for k in range(6)]
    width_px, height_px = VIDEO_SIZE_PX
    config = WorldConfig(hires_width_px=width_px, hires_height_px=height_px)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), VIDEO_FPS, VIDEO_SIZE_PX)
    try:
        with World(config) as world:
            world.set_scene(Scene(person_dir, person_yaw_deg=0.0, light=Light()))
            for pose in poses:
                writer.write(cv2.cvtColor(world.render_hires(pose), cv2.COLOR_RGB2BGR))
    finally:
        writer.release()


def main() -> int:
    from activeface.sim.humans import build_people

    with tempfile.TemporaryDirectory() as root:
        people = build_people(seed=PEOPLE_SEED, count=3, out_root=Path(root))
        render_person_video(people[0], VIDEO_PATH)
    print(f"wrote {VIDEO_PATH} ({VIDEO_PATH.stat().st_size} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
