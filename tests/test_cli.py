"""The console script end to end: gallery and identify commands against a real server."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from activeface.cli import main
from activeface.process import ServerProcess, python_argv
from activeface.samples import load_photo, variant

pytestmark = pytest.mark.integration


def _cli(*args: str, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        python_argv("-m", "activeface", *args),
        capture_output=True,
        text=True,
        env={**os.environ, **env},
        timeout=120,
    )


def test_help_lists_the_commands() -> None:
    result = _cli("--help", env={})
    assert result.returncode == 0
    for command in ("server", "gallery", "identify", "demo", "bench"):
        assert command in result.stdout


def test_settings_out_of_bounds_are_one_line_errors(tmp_path: Path) -> None:
    for args, env, field in (
        (("server", "--port", "70000", "--data-dir", str(tmp_path)), {}, "port"),
        (("edge",), {"ACTIVEFACE_ONNX_THREADS": "-1"}, "onnx_threads"),
    ):
        result = _cli(*args, env=env)
        assert result.returncode == 2, result.stderr
        assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr
        assert result.stderr.startswith(f"activeface: error: bad setting: {field}:")


def test_gallery_enroll_list_identify_delete(
    server: ServerProcess, api_key: str, tmp_path: Path
) -> None:
    env = {"ACTIVEFACE_SERVER_URL": server.url, "ACTIVEFACE_API_KEY": api_key}
    enroll_image = tmp_path / "hopper.jpg"
    query_image = tmp_path / "query.jpg"
    load_photo("grace_hopper").save(enroll_image)
    variant(load_photo("grace_hopper")).save(query_image)

    enrolled = _cli("gallery", "enroll", "cli_hopper", str(enroll_image), env=env)
    assert enrolled.returncode == 0, enrolled.stderr
    identity_id = json.loads(enrolled.stdout)["id"]
    listed = json.loads(_cli("gallery", "list", env=env).stdout)
    assert "cli_hopper" in {item["name"] for item in listed}
    identified = json.loads(_cli("identify", str(query_image), env=env).stdout)
    assert identified["faces"][0]["identity"] in {"cli_hopper", "grace_hopper"}
    deleted = _cli("gallery", "delete", identity_id, env=env)
    assert deleted.returncode == 0
    listed = json.loads(_cli("gallery", "list", env=env).stdout)
    assert "cli_hopper" not in {item["name"] for item in listed}


def test_service_errors_are_reported_without_a_traceback(server: ServerProcess) -> None:
    result = _cli(
        "gallery", "delete", "no-such-id",
        env={"ACTIVEFACE_SERVER_URL": server.url, "ACTIVEFACE_API_KEY": "wrong"},
    )  # fmt: skip
    assert result.returncode == 2
    assert "403 wrong_api_key" in result.stderr and result.stderr.count("\n") == 1
    assert "Traceback" not in result.stderr


@pytest.mark.parametrize(
    ("argv", "missing", "extra"),
    [
        (["sim", "--drone", "d1"], "pybullet", "sim"),
        (["camera", "--source", "0"], "cv2", "robots"),
    ],
)
def test_a_command_whose_extra_is_missing_names_it_in_one_line(
    argv: list[str],
    missing: str,
    extra: str,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """As on an install without that extra: importing the module fails."""
    for name in list(sys.modules):
        if name == missing or name.startswith(f"{missing}."):
            monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, missing, None)  # `import missing` raises
    for name in list(sys.modules):
        if name.startswith(("activeface.sim", "activeface.robots")):
            monkeypatch.delitem(sys.modules, name)
    assert main(argv) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert f"needs {missing}" in line and f"activeface[{extra}]" in line


def test_json_output_is_one_object_as_every_json_flag_says(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--json`` says "Print one JSON object" on every command that has it; the commands that
    print at once (no server, no benchmark run) are run here and print one."""
    import argparse

    from activeface.cli import build_parser

    def leaves(
        parser: argparse.ArgumentParser, path: tuple[str, ...] = ()
    ) -> Iterator[tuple[tuple[str, ...], argparse.ArgumentParser]]:
        subparsers = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subparsers:
            yield path, parser
            return
        for name, child in subparsers[0].choices.items():
            yield from leaves(child, (*path, name))

    with_json = {
        " ".join(path): next(a for a in parser._actions if "--json" in a.option_strings)
        for path, parser in leaves(build_parser())
        if any("--json" in a.option_strings for a in parser._actions)
    }
    assert {"keys list", "models list"} <= set(with_json)
    for command, flag in with_json.items():
        if flag.dest == "json_output":  # JsonOutput; others (demo --json PATH) write a file
            assert flag.help and "one JSON object" in flag.help, (command, flag.help)
    keys_file = tmp_path / "keys.json"
    assert main(["keys", "add", "--name", "d1", "--scope", "recognize",
                 "--keys-file", str(keys_file)]) == 0  # fmt: skip
    capsys.readouterr()
    for argv in (["keys", "list", "--json", "--keys-file", str(keys_file)],
                 ["models", "list", "--json"]):  # fmt: skip
        assert main(argv) == 0
        printed = json.loads(capsys.readouterr().out)
        assert isinstance(printed, dict), (argv, printed)
