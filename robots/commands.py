"""``activeface camera``, ``activeface mavlink``, ``activeface ros2`` and ``bench camera``."""

from __future__ import annotations

import argparse
from typing import Any


def register(subparsers: Any, bench_subparsers: Any) -> None:
    from activeface.config import add_command
    from activeface.robots.settings import (
        CameraBenchOptions,
        CameraSettings,
        MavlinkSettings,
        Ros2Settings,
    )

    add_command(
        subparsers, "camera",
        "an OpenCV camera, video file or stream -> camera/rgb and camera/hires over Zenoh",
        run_camera, CameraSettings,
    )  # fmt: skip
    add_command(
        bench_subparsers, "camera",
        "a 1280x720 video file through activeface camera: capture -> camera/rgb latency",
        run_bench_camera, CameraBenchOptions,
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
    import json

    from activeface.config import options_from_args
    from activeface.robots.camera import serve
    from activeface.robots.settings import CameraSettings

    summary = serve(options_from_args(CameraSettings, args))
    print(json.dumps({"camera": summary}))
    return 0


def run_bench_camera(args: argparse.Namespace) -> int:
    from activeface.config import options_from_args
    from activeface.reporting import print_report
    from activeface.robots.bench_camera import run_camera_benchmark
    from activeface.robots.settings import CameraBenchOptions

    options = options_from_args(CameraBenchOptions, args)
    print_report(run_camera_benchmark(options), as_json=options.json_output)
    return 0


def run_mavlink(args: argparse.Namespace) -> int:
    import json

    from activeface.config import options_from_args
    from activeface.robots.mavlink import serve
    from activeface.robots.settings import MavlinkSettings

    summary = serve(options_from_args(MavlinkSettings, args))
    print(json.dumps({"mavlink": summary}))
    return 0


def run_ros2(args: argparse.Namespace) -> int:
    import json

    from activeface.config import options_from_args
    from activeface.robots.ros2 import serve
    from activeface.robots.settings import Ros2Settings

    summary = serve(options_from_args(Ros2Settings, args))
    print(json.dumps({"ros2": summary}))
    return 0
