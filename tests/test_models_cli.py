"""The shipped policies as package data: ``activeface models list|path``, shipped names for the
edge's and the demo's ``--policy``, and a wheel built from this tree that carries them."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from activeface.client.settings import DemoSettings, EdgeSettings
from activeface.digests import sha256_file
from activeface.policies import UnknownPolicy, shipped_dir, shipped_policy
from activeface.process import python_argv

REPO = Path(__file__).resolve().parents[1]
MODELS = REPO / "models"
SHIPPED = {"policy-setup1", "policy-setup1.int8", "policy-setup2", "policy-setup2.int8"}


def _cli(*args: str, cwd: Path | None = None, **env: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        python_argv("-m", "activeface", *args),
        capture_output=True,
        text=True,
        cwd=cwd,
        env={**os.environ, **env},
        timeout=60,
    )


def _policy_files(directory: Path) -> dict[str, int]:
    """File name -> bytes of the ONNX files and model cards in ``directory``."""
    return {
        p.name: p.stat().st_size
        for p in directory.iterdir()
        if p.suffix in (".onnx", ".json") and p.is_file()
    }


@pytest.mark.integration
def test_models_list_names_every_shipped_file_with_its_card(tmp_path: Path) -> None:
    result = _cli("models", "list", "--json", cwd=tmp_path)  # not from the source tree
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert Path(report["dir"]) == shipped_dir() == MODELS.resolve()
    rows = {row["name"]: row for row in report["policies"]}
    assert set(rows) == SHIPPED
    for name, row in rows.items():
        path = Path(row["path"])
        assert path.is_absolute() and path.name == name + ".onnx"
        assert row["bytes"] == path.stat().st_size
        assert row["sha256"] == sha256_file(path)  # the card's digest is the file's
        assert row["setup"] == int(name[len("policy-setup")])
        assert row["card"] == name.split(".")[0] + ".json"
    table = _cli("models", "list", cwd=tmp_path)
    assert table.returncode == 0, table.stderr
    lines = table.stdout.splitlines()
    assert lines[0] == f"{shipped_dir()}:" and lines[1].split()[:3] == ["name", "setup", "bytes"]
    assert {line.split()[0] for line in lines[2:]} == SHIPPED


@pytest.mark.integration
def test_models_path_prints_the_absolute_path_of_a_shipped_policy(tmp_path: Path) -> None:
    for name in ("setup2", "policy-setup2", "policy-setup2.onnx"):
        result = _cli("models", "path", name, cwd=tmp_path)
        assert result.returncode == 0, result.stderr
        assert result.stdout == f"{MODELS.resolve() / 'policy-setup2.onnx'}\n"
    int8 = _cli("models", "path", "setup1.int8", cwd=tmp_path)
    assert Path(int8.stdout.strip()) == MODELS.resolve() / "policy-setup1.int8.onnx"


@pytest.mark.integration
@pytest.mark.parametrize(
    ("args", "named"),
    [
        (("models", "path", "setup3"), "no shipped policy named 'setup3'"),
        (("models", "path", "policy-setup1.int4"), "no shipped policy"),
        (("models", "path"), "name"),
        (("edge", "--policy", "setup9"), "policy: Value error, no shipped policy named 'setup9'"),
    ],
    ids=["unknown", "unknown-variant", "no-name", "edge-unknown"],
)
def test_an_unknown_policy_name_is_one_line_and_exit_code_2(
    args: tuple[str, ...], named: str, tmp_path: Path
) -> None:
    result = _cli(*args, cwd=tmp_path)
    assert result.returncode == 2, result.stdout + result.stderr
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr, result.stderr
    assert named in result.stderr, result.stderr
    if "shipped policy" in named:
        assert "(shipped: setup1, setup1.int8, setup2, setup2.int8)" in result.stderr


def test_the_edge_and_the_demo_take_a_shipped_name_or_a_path(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    assert EdgeSettings(policy=Path("setup2")).policy == MODELS.resolve() / "policy-setup2.onnx"
    assert DemoSettings(policy=Path("policy-setup1")).policy == shipped_policy("setup1")
    monkeypatch.setenv("ACTIVEFACE_POLICY", "setup1.int8")
    assert EdgeSettings().policy == MODELS.resolve() / "policy-setup1.int8.onnx"
    monkeypatch.delenv("ACTIVEFACE_POLICY")
    # A path is a path: a file of that name wins, and a missing file in a folder is left for
    # the edge to report when it loads the policy.
    (tmp_path / "setup2").write_bytes(b"mine")
    assert EdgeSettings(policy=Path("setup2")).policy == Path("setup2")
    assert EdgeSettings(policy=Path("exports/p.onnx")).policy == Path("exports/p.onnx")
    assert EdgeSettings().policy is None and DemoSettings().policy is None
    with pytest.raises(UnknownPolicy, match="setup3"):
        shipped_policy("setup3")


def test_the_edge_runs_a_shipped_policy_by_name() -> None:
    from activeface.client.edge import build_controller
    from activeface.client.http import RecognitionClient

    with RecognitionClient() as client:  # never called by a policy controller
        controller = build_controller(EdgeSettings(policy=Path("setup2.int8")), client)
    assert (controller.name, controller.setup) == ("policy", 2)  # from the verified card
    decision = controller.decide(np.zeros((300, 400, 3), np.uint8))
    assert len(decision.probs) == 5  # stay, forward, backward, arc left, arc right


def _package_dirs() -> set[str]:
    """The top-level folders pyproject's package-dir maps (tomllib is Python 3.11+)."""
    text = (REPO / "pyproject.toml").read_text()
    (line,) = re.findall(r"^package-dir = \{(.*)\}$", text, re.M)
    return {folder.split("/")[0] for folder in re.findall(r'=\s*"([\w/]+)"', line)}


@pytest.mark.integration
def test_a_wheel_built_from_this_tree_ships_the_policies_and_finds_them(tmp_path: Path) -> None:
    # A copy: setuptools builds in the source tree (build/), where the editable install lives.
    source = tmp_path / "src"
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for folder in _package_dirs():
        shutil.copytree(REPO / folder, source / folder, ignore=ignore)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, source / name)
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
         "--no-index", "-w", str(tmp_path / "dist"), str(source)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert build.returncode == 0, build.stdout + build.stderr
    (wheel,) = (tmp_path / "dist").glob("activeface-*.whl")
    with zipfile.ZipFile(wheel) as archive:
        shipped = {
            Path(info.filename).name: info.file_size
            for info in archive.infolist()
            if info.filename.startswith("activeface/models/")
        }
        archive.extractall(tmp_path / "site")
    expected = _policy_files(MODELS)
    assert {n: s for n, s in shipped.items() if n != "__init__.py"} == expected
    assert len(expected) == 6 and max(expected.values()) < 10 << 20  # PyPI's 10 MB per file
    # Imported from the unpacked wheel (dependencies from this environment), the commands
    # find the policies inside it.
    site = (tmp_path / "site").resolve()
    probe = (
        "import sys; sys.path.insert(0, sys.argv[1]); from activeface.cli import main; "
        "sys.exit(main(['models', 'path', 'setup1']))"
    )
    found = subprocess.run(
        python_argv("-c", probe, str(site)),
        capture_output=True, text=True, cwd=tmp_path, timeout=60,
    )  # fmt: skip
    assert found.returncode == 0, found.stderr
    assert found.stdout == f"{site / 'activeface' / 'models' / 'policy-setup1.onnx'}\n"
