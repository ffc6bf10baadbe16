"""Shared simulator fixtures: a few real generated people, built once per test session."""

from __future__ import annotations

from pathlib import Path

import pytest

from activeface.sim.humans import build_people
from activeface.sim.world import WorldConfig

PEOPLE_SEED = 7


@pytest.fixture(scope="session")
def people(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Three screened people from seed 7."""
    return build_people(seed=PEOPLE_SEED, count=3, out_root=tmp_path_factory.mktemp("people"))


@pytest.fixture(scope="session")
def small_world() -> WorldConfig:
    """Small frames keep the real renderer and recognizer quick; the 480x360 recognition
    camera shows a face of ~55 px at 1 m, which the simulated detector finds."""
    return WorldConfig(
        policy_width_px=80,
        policy_height_px=60,
        hires_width_px=480,
        hires_height_px=360,
        min_distance_m=0.5,
        max_distance_m=1.0,
        arc_step_deg=60.0,
    )
