"""Server settings: the simulated-people preset and its precedence rules."""

from __future__ import annotations

import io

import pytest
from PIL import Image

from activeface.cli import build_parser
from activeface.config import options_from_args
from activeface.decision import (
    DEFAULT_CUTOFF_DISTANCE,
    SIMULATED_CUTOFF_DISTANCE,
    SIMULATED_DETECTOR,
    SIMULATED_UPSAMPLE,
)
from activeface.errors import CommandError
from activeface.server.bench.options import ServerBenchOptions
from activeface.server.bench.server import benchmark_image
from activeface.server.settings import ServerSettings


def test_real_people_keep_the_service_defaults() -> None:
    settings = ServerSettings()
    assert settings.cutoff_distance == DEFAULT_CUTOFF_DISTANCE
    assert (settings.detector, settings.upsample) == ("mmod", 0)
    assert settings.min_face_px == 0  # 40 (the HOG band) is not yet the default: its cost


def test_the_minimum_face_size_comes_from_the_environment_and_the_flag(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("ACTIVEFACE_MIN_FACE_PX", "80")
    assert ServerSettings().min_face_px == 80
    args = build_parser().parse_args(["server", "--min-face-px", "60", "--max-face-px", "900"])
    settings = options_from_args(ServerSettings, args)
    assert (settings.min_face_px, settings.max_face_px) == (60, 900)


def test_bench_server_takes_the_image_size_and_refuses_one_too_small() -> None:
    parser = build_parser()
    args = parser.parse_args(["bench", "server", "--size", "1024x768", "--min-face-px", "80"])
    assert options_from_args(ServerBenchOptions, args).size == (1024, 768)
    assert Image.open(io.BytesIO(benchmark_image((1024, 768)))).size == (1024, 768)
    with pytest.raises(CommandError, match="size"):
        options_from_args(
            ServerBenchOptions, parser.parse_args(["bench", "server", "--size", "9x9"])
        )


def test_simulated_people_get_the_simulator_cutoff_and_detector() -> None:
    settings = ServerSettings(people="simulated")
    assert settings.cutoff_distance == SIMULATED_CUTOFF_DISTANCE
    assert (settings.detector, settings.upsample) == (SIMULATED_DETECTOR, SIMULATED_UPSAMPLE)


def test_explicit_fields_win_over_the_preset(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ACTIVEFACE_PEOPLE", "simulated")
    monkeypatch.setenv("ACTIVEFACE_CUTOFF_DISTANCE", "0.5")
    settings = ServerSettings(detector="hog")
    assert settings.people == "simulated"
    assert settings.cutoff_distance == 0.5
    assert settings.detector == "hog"
    assert settings.upsample == SIMULATED_UPSAMPLE
