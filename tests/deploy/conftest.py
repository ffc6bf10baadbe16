"""Fixtures of the deploy tests: the development certificates, made once by the real script."""

from __future__ import annotations

from pathlib import Path

import pytest
from deploy_files import DEV_CERT_DRONES, DEV_CERTS, find_tool, run_tool


@pytest.fixture(scope="session")
def dev_certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """deploy/tls/make-dev-certs.sh run into a temporary folder, for drones d1 and d2."""
    if find_tool("openssl") is None:
        pytest.skip("openssl missing: apt-get install -y openssl")
    out = tmp_path_factory.mktemp("tls") / "dev"
    argv = [str(DEV_CERTS), "--out", str(out)]
    for drone in DEV_CERT_DRONES:
        argv += ["--drone", drone]
    result = run_tool(argv)
    assert result.returncode == 0, result.stdout + result.stderr
    return out
