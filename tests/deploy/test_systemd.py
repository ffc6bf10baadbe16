"""The systemd units: systemd-analyze verify, hardening, one unit per process."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from deploy_files import UNITS, find_tool, run_tool, systemd_values, unit_env_file

pytestmark = pytest.mark.integration


def _systemd_analyze() -> str:
    tool = find_tool("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze missing: apt-get install -y systemd")
    return tool


def _verify(unit_text: str, name: str, directory: Path) -> str:
    """``systemd-analyze verify`` output for a copy of a unit whose ExecStart binary is this
    venv's activeface (verify insists that the binary exists)."""
    activeface = find_tool("activeface")
    assert activeface, "the activeface console script is not installed"
    copy = directory / name
    copy.write_text(re.sub(r"^ExecStart=\S+", f"ExecStart={activeface}", unit_text, flags=re.M))
    result = run_tool([_systemd_analyze(), "verify", "--man=no", str(copy)])
    return (result.stdout + result.stderr).strip() + ("" if result.returncode == 0 else " (rc)")


@pytest.mark.parametrize("path", UNITS, ids=lambda p: p.name)
def test_systemd_unit_verifies(path: Path, tmp_path: Path) -> None:
    assert _verify(path.read_text(), path.name, tmp_path) == ""
    # verify exits 0 on bad values and only prints them, which is why output must be empty.
    broken = path.read_text().replace("ProtectSystem=strict", "ProtectSystem=everything")
    assert "protect system" in _verify(broken, path.name, tmp_path).lower()


@pytest.mark.parametrize("path", UNITS, ids=lambda p: p.name)
def test_systemd_unit_runs_hardened_as_its_own_user(path: Path) -> None:
    def value(key: str) -> str:
        (found,) = systemd_values(path, key)
        return found

    assert value("User") not in ("root", "0", "")
    assert value("NoNewPrivileges") == "yes"
    assert value("ProtectSystem") in ("strict", "full")
    assert value("Restart") in ("always", "on-failure")
    assert value("CapabilityBoundingSet") == ""
    unit_env_file(path)


def test_edge_unit_exists() -> None:
    assert "activeface-edge.service" in {u.name for u in UNITS}
