"""Shared fixtures: real sample photos, a real server process on a loopback socket and a private
PostgreSQL cluster."""

from __future__ import annotations

import fcntl
import json
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import pytest
from no_processes import PROCESS_FIXTURES, SLOW_FIXTURES, refuse_processes

from activeface.process import ServerProcess
from activeface.samples import load_photo, to_jpeg, variant

if TYPE_CHECKING:
    from postgres import PostgresCluster

    from activeface.sim.settings import WorldConfig

API_KEY = "test-key-0123456789"


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--no-processes",
        action="store_true",
        help="fail any test that starts a process or listens on a socket (make test-fast)",
    )


def pytest_configure(config: pytest.Config) -> None:
    if config.getoption("--no-processes"):
        refuse_processes()


#: Every test's time of each run (set-up + call + teardown, slowest first): where the suite's
#: minutes go, kept for the next change that wants to cut them (docs/benchmarks.md).
DURATIONS_FILE = (
    Path(__file__).resolve().parents[1]
    / "build"
    / f"test-durations-py{sys.version_info.major}.{sys.version_info.minor}.txt"
)
_durations: dict[str, float] = {}


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    _durations[report.nodeid] = _durations.get(report.nodeid, 0.0) + report.duration


def pytest_sessionfinish(session: pytest.Session) -> None:
    if not _durations or hasattr(session.config, "workerinput"):  # xdist workers: the main one
        return
    DURATIONS_FILE.parent.mkdir(exist_ok=True)
    ranked = sorted(_durations.items(), key=lambda item: -item[1])
    lines = [f"{seconds:8.2f} s  {nodeid}" for nodeid, seconds in ranked]
    total = sum(_durations.values())
    DURATIONS_FILE.write_text(f"{total:8.1f} s in {len(ranked)} tests\n" + "\n".join(lines) + "\n")


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Mark every test by the fixtures it reaches (directly or through other fixtures), so a new
    test that needs a server or generated people leaves ``make test-fast`` without a word."""
    for item in items:
        reached = set(getattr(item, "fixturenames", ()))
        if reached & PROCESS_FIXTURES:
            item.add_marker(pytest.mark.integration)
        if reached & SLOW_FIXTURES:
            item.add_marker(pytest.mark.slow)


@pytest.fixture(scope="session")
def api_key() -> str:
    return API_KEY


@pytest.fixture(scope="session")
def hopper_jpeg() -> bytes:
    return to_jpeg(load_photo("grace_hopper"))


@pytest.fixture(scope="session")
def hopper_variant_jpeg() -> bytes:
    """A different image of the same face (re-framed, mirrored, tilted, relit)."""
    return to_jpeg(variant(load_photo("grace_hopper")))


@pytest.fixture(scope="session")
def collins_jpeg() -> bytes:
    return to_jpeg(load_photo("eileen_collins"))


@pytest.fixture(
    scope="session",
    params=[("onnx", "mmod"), ("dlib", "hog")],
    ids=["onnx-mmod", "dlib-hog"],
)
def server(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[ServerProcess]:
    """``activeface server`` as a child process, once per backend.

    dlib-bin's MMOD takes seconds per image here, so the dlib backend runs with dlib's HOG
    detector; the ONNX backend runs the default MMOD detector.
    """
    backend, detector = request.param
    data_dir: Path = tmp_path_factory.mktemp(f"server-{backend}")
    with ServerProcess(
        data_dir,
        extra_args=["--backend", backend, "--detector", detector],
        env={"ACTIVEFACE_API_KEY": API_KEY},
    ) as process:
        yield process


# -- simulator fixtures: a few real generated people, built once per test session ----------

PEOPLE_SEED = 7


@pytest.fixture(scope="session")
def people(tmp_path_factory: pytest.TempPathFactory, worker_id: str) -> list[Path]:
    """Three screened people from seed 7, built once per run: with parallel workers (``make
    test``), the first to ask builds them in the run's shared temp folder while the others wait
    on a file lock, then all read them (no test writes to them)."""
    from activeface.sim.humans import build_people

    run_root = tmp_path_factory.getbasetemp()
    if worker_id != "master":  # each xdist worker's base is a folder of the run's
        run_root = run_root.parent
    with (run_root / "people.lock").open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        built = run_root / "people.json"
        if built.exists():
            return [Path(folder) for folder in json.loads(built.read_text())]
        folders = build_people(seed=PEOPLE_SEED, count=3, out_root=run_root / "people")
        built.write_text(json.dumps([str(folder) for folder in folders]))
        return folders


@pytest.fixture(scope="session")
def small_world() -> WorldConfig:
    """Small frames keep the real renderer and recognizer quick; the 480x360 recognition
    camera shows a face of ~55 px at 1 m, which the simulated detector finds."""
    from activeface.sim.settings import WorldConfig

    return WorldConfig(
        policy_width_px=80,
        policy_height_px=60,
        hires_width_px=480,
        hires_height_px=360,
        min_distance_m=0.5,
        max_distance_m=1.0,
        arc_step_deg=60.0,
    )


# -- PostgreSQL: one private cluster per test session (tests/postgres.py) -------------------


@pytest.fixture(scope="session")
def postgres_cluster() -> Iterator[PostgresCluster]:
    """A private PostgreSQL server on 127.0.0.1, started (~1.3 s) by the first test that asks."""
    from postgres import PostgresCluster

    with PostgresCluster() as cluster:
        yield cluster


@pytest.fixture
def postgres_url(postgres_cluster: PostgresCluster) -> Iterator[str]:
    """The URL of a fresh empty database of its own for one test, dropped after it."""
    with postgres_cluster.fresh_database() as url:
        yield url
