"""``activeface camera``, ``activeface mavlink``, ``activeface ros2`` and ``bench camera``."""

from __future__ import annotations

import argparse
from typing import Any


def register(subparsers: Any, bench_subparsers: Any) -> None:
    from activeface.config import add_command
    from activeface.robots.settings import CameraSettings, MavlinkSettings, Ros2Settings

    add_command(
        subparsers, "camera",
        "an OpenCV camera, video file or stream -> camera/rgb and camera/hires over Zenoh",
        run_camera, CameraSettings,
    )  # fmt: skip
    add_command(
        subparsers, "mavlink",
        "cmd over Zenoh -> MAVLink offboard setpoints; the vehicle's telemetry back",
        run_mavlink, MavlinkSettings,
    )  # fmt: skip
    add_command(
        subparsers, "ros2",
        "a ROS 2 system (CDR over Zenoh): its camera in, the edge's commands out",
        run_ros2, Ros2Settings,
    )  # fmt: skip


def run_camera(args: argparse.Namespace) -> int:
    raise NotImplementedError  # robots/camera.py


def run_mavlink(args: argparse.Namespace) -> int:
    raise NotImplementedError  # robots/mavlink.py


def run_ros2(args: argparse.Namespace) -> int:
    raise NotImplementedError  # robots/ros2.py
