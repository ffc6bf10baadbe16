"""Cache builds on a real local Ray cluster (``ray start --head``, 2 CPUs) give the cache a local
process pool gives, to the content digest."""

from __future__ import annotations

import os
import secrets
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from activeface.cli import main
from activeface.process import free_port
from activeface.sim.reach import SIMULATED_REACH
from activeface.sim.recognition_table import RecognitionTable
from activeface.sim.render_cache import TABLE, BuildStats, RenderCache, build, plan_cache
from activeface.sim.settings import WorldConfig

pytestmark = pytest.mark.integration

RAY = str(Path(sys.executable).with_name("ray"))


@pytest.fixture(scope="module")
def ray_head() -> Iterator[str]:
    """A Ray head node with 2 CPUs on loopback, with token authentication (Ray's default) by a
    token file of its own; its address. (``ray stop`` at the end stops the Ray processes of this
    user on this machine: the test runs its own.)"""
    # Ray's sockets live under its temp dir, whose path must stay short (AF_UNIX limit).
    temp_dir = tempfile.mkdtemp(prefix="ray", dir="/tmp")
    token = Path(temp_dir) / "auth_token"
    token.write_text(secrets.token_hex(32))
    token.chmod(0o600)
    saved = os.environ.get("RAY_AUTH_TOKEN_PATH")
    os.environ["RAY_AUTH_TOKEN_PATH"] = str(token)  # this process is the cluster's driver
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    port = free_port()
    started = subprocess.run(
        [RAY, "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}",
         "--num-cpus=2", "--include-dashboard=false", "--disable-usage-stats",
         f"--temp-dir={temp_dir}"],
        env=env, timeout=180, capture_output=True, text=True,
    )  # fmt: skip
    assert started.returncode == 0, started.stderr[-2000:]
    try:
        yield f"127.0.0.1:{port}"
    finally:
        subprocess.run([RAY, "stop", "--force"], env=env, timeout=120, capture_output=True)
        shutil.rmtree(temp_dir, ignore_errors=True)
        if saved is None:
            os.environ.pop("RAY_AUTH_TOKEN_PATH", None)
        else:
            os.environ["RAY_AUTH_TOKEN_PATH"] = saved


def test_a_build_on_a_ray_cluster_equals_the_local_build(
    people: list[Path], ray_head: str, tmp_path: Path
) -> None:
    config = WorldConfig(
        policy_width_px=80, policy_height_px=60, hires_width_px=480, hires_height_px=360,
        min_distance_m=0.5, max_distance_m=0.8, arc_step_deg=90.0,
    )  # fmt: skip
    spec = plan_cache(config, people[:2], setup=2, seed=9, reach=SIMULATED_REACH)
    list(build(tmp_path / "local", spec, workers=2))
    stats = BuildStats()
    list(build(tmp_path / "ray", spec, workers=2, stats=stats, ray_address=ray_head))
    assert stats.rows_recognised == len(spec.scenes) * len(spec.radius_steps)
    local, on_ray = (RenderCache.load(tmp_path / name) for name in ("local", "ray"))
    assert on_ray.content_digest() == local.content_digest()
    tables = [RecognitionTable.load(tmp_path / name / TABLE) for name in ("local", "ray")]
    np.testing.assert_array_equal(tables[0].distance, tables[1].distance)
    assert tables[1].done.all()


def test_an_unreachable_ray_cluster_is_one_line(
    people: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = [
        "sim", "cache", "build", "--humans", str(people[0].parent), "--out", str(tmp_path / "c"),
        "--people", "1", "--policy-size", "80x60", "--hires-size", "480x360",
        "--max-distance-m", "0.6", "--arc-step-deg", "90", "--ray", f"127.0.0.1:{free_port()}",
    ]  # fmt: skip
    assert main(args) == 2
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert "Ray cluster" in error and "Traceback" not in error
