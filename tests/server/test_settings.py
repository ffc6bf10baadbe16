"""Server settings: the simulated-people preset and its precedence rules."""

from __future__ import annotations

import pytest

from activeface.decision import (
    DEFAULT_CUTOFF_DISTANCE,
    SIMULATED_CUTOFF_DISTANCE,
    SIMULATED_DETECTOR,
    SIMULATED_UPSAMPLE,
)
from activeface.server.settings import ServerSettings


def test_real_people_keep_the_service_defaults() -> None:
    settings = ServerSettings()
    assert settings.cutoff_distance == DEFAULT_CUTOFF_DISTANCE
    assert (settings.detector, settings.upsample) == ("mmod", 0)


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
