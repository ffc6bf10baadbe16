"""Shared fixtures: real sample photos and a real server process on a loopback socket."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from activeface.process import ServerProcess
from activeface.samples import load_photo, to_jpeg, variant

API_KEY = "test-key-0123456789"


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
