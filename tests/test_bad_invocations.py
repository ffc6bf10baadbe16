"""Every ``activeface`` subcommand, given a bad value: one line on stderr, exit status 2, no
traceback, and nothing started (each case fails in the parser or the command's own checks)."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from activeface.cli import build_parser, main


def _leaf_commands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()) -> set[str]:
    subparsers = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subparsers:
        return {" ".join(path)}
    leaves = set() if parser.get_default("run") is None else {" ".join(path)}
    for name, child in subparsers[0].choices.items():
        leaves |= _leaf_commands(child, (*path, name))
    return leaves


def _cases(tmp: Path) -> dict[str, tuple[list[str], str]]:
    """Subcommand -> (a bad invocation, a word its error names)."""
    missing = str(tmp / "missing")
    a_file = tmp / "a_file"  # written by the test: not a directory
    return {
        "bench server": (["bench", "server", "--requests", "many"], "invalid int"),
        "bench load": (["bench", "load", "--clients", "many"], "invalid int"),
        "bench memory": (["bench", "memory", "--settle-s", "soon"], "invalid float"),
        "bench recognizer": (["bench", "recognizer", "--runs", "1.5"], "invalid int"),
        "bench gallery": (["bench", "gallery", "--identities", "many"], "invalid int"),
        "bench sim": (["bench", "sim", "--steps", "many"], "invalid int"),
        "bench cache": (["bench", "cache", "--humans-seed", "2", "--humans", "1"], "humans"),
        "bench pipeline": (["bench", "pipeline", "--distances-m", "near"], "invalid float"),
        "bench camera": (["bench", "camera", "--frames", "many"], "invalid int"),
        "bench check": (["bench", "check", "--tolerance", "lots"], "invalid float"),
        "bench rule-reach": (["bench", "rule-reach", "--distances-m", "30"], "0.5-20 m"),
        "camera": (["camera", "--source", missing], "no such file"),
        "mavlink": (["mavlink", "--connect", "udp://x:1"], "connect"),
        "ros2": (["ros2", "--cmd-topic", "cmd_vel"], "cmd_topic"),
        "server": (["server", "--port", "70000", "--data-dir", missing], "port"),
        "models convert": (["models", "convert", "--cache-dir", str(a_file / "x")], "cache"),
        "models list": (["models", "list", "setup1"], "unrecognized arguments"),
        "models path": (["models", "path", "setup3"], "no shipped policy"),
        "keys add": (["keys", "add", "--name", "drone-1", "--scope", "everything"],
                     "invalid choice"),
        "keys list": (["keys", "list", "--keys-file", str(a_file / "keys.json")],
                      "cannot read the keys file"),
        "keys revoke": (["keys", "revoke", "nobody", "--keys-file", str(tmp / "k.json")],
                        "no key named"),
        "keys rotate": (["keys", "rotate", "--keys-file", str(tmp / "k.json")], "name"),
        "gallery enroll": (["gallery", "enroll", "someone", missing], "cannot read"),
        "gallery list": (["gallery", "list", "--server", "ftp://example"], "server_url"),
        "gallery delete": (["gallery", "delete", "x", "--server", "nowhere"], "server_url"),
        "gallery copy": (["gallery", "copy", "--source", "mysql://x", "--target", "y"], "source"),
        "identify": (["identify", missing], "cannot read"),
        "demo": (["demo", "--setup", "3"], "invalid choice"),
        "edge": (["edge", "--controller", "oracle"], "invalid choice"),
        "humans build": (["humans", "build", "--seed", "x", "--out", missing], "invalid int"),
        "humans check": (["humans", "check", missing], "no people"),
        "humans preview": (["humans", "preview", missing, "--out", str(tmp / "p.png")],
                           "no people"),
        "humans gallery": (["humans", "gallery", missing, "--size", "big"], "WIDTHxHEIGHT"),
        "sim": (["sim"], "--human"),
        "sim cache build": (["sim", "cache", "build", "--humans", missing, "--out", missing],
                            "no people"),
        "sim cache info": (["sim", "cache", "info", missing], "no render cache"),
        "sim cache oracle": (["sim", "cache", "oracle", missing, "--budget", "0"], "budget"),
        "train": (["train", "--setup", "1", "--steps", "10", "--out", missing, "--cache", missing],
                  "no render cache"),
        "export": (["export", missing, "--out", str(tmp / "p.onnx")], "not a training run"),
        "eval table1": (["eval", "table1", "--distances-m", "-1"], "positive"),
        "eval table2": (["eval", "table2", "--methods", "oracle-of-delphi"], "invalid choice"),
    }  # fmt: skip


def test_every_subcommand_has_a_case(tmp_path: Path) -> None:
    assert _leaf_commands(build_parser()) == set(_cases(tmp_path))


@pytest.mark.parametrize("command", sorted(_cases(Path("/cases"))))
def test_a_bad_invocation_is_one_line_and_exit_code_2(
    command: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    for name in ("ACTIVEFACE_SERVER_URL", "ACTIVEFACE_DRONE"):
        monkeypatch.delenv(name, raising=False)
    (tmp_path / "a_file").write_text("not a directory")
    argv, named = _cases(tmp_path)[command]
    with pytest.raises(SystemExit) as exit_info:
        raise SystemExit(main(argv))
    err = capsys.readouterr().err
    assert exit_info.value.code == 2, (argv, err)
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert named in err, err


def _commands_with(flag: str) -> set[str]:
    """The leaf commands that take ``flag``."""
    parser = build_parser()
    found = set()
    for command in _leaf_commands(parser):
        sub = parser
        for word in command.split():
            (action,) = [a for a in sub._actions if isinstance(a, argparse._SubParsersAction)]
            sub = action.choices[word]
        if any(flag in action.option_strings for action in sub._actions):
            found.add(command)
    return found


def _key_file_cases(tmp: Path) -> dict[str, list[str]]:
    """Command taking ``--api-key-file`` -> the rest of an invocation that would run (the
    image, ``tmp/face.jpg``, is the test's to write: it is read only once the key is)."""
    image = tmp / "face.jpg"
    server = "http://127.0.0.1:9"
    return {
        "bench load": ["--url", server],
        "edge": ["--controller", "static", "--server", server],
        "gallery delete": ["some-id", "--server", server],
        "gallery enroll": ["someone", str(image), "--server", server],
        "gallery list": ["--server", server],
        "identify": [str(image), "--server", server],
    }


def test_every_command_with_a_key_file_has_a_case(tmp_path: Path) -> None:
    assert _commands_with("--api-key-file") == set(_key_file_cases(tmp_path))


@pytest.mark.parametrize("command", sorted(_key_file_cases(Path("/cases"))))
@pytest.mark.parametrize("which", ["missing", "a directory", "empty", "unreadable"])
def test_a_key_file_named_but_missing_or_unreadable_is_one_line_and_exit_2(
    command: str,
    which: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Never "no key": the command stops before any request, naming the file."""
    import os

    # A key in the environment too: the file named on the command line still wins, and is read.
    monkeypatch.setenv("ACTIVEFACE_API_KEY", "a-key-from-the-environment")
    (tmp_path / "face.jpg").write_bytes(b"\xff\xd8\xff")
    key_file = tmp_path / "api_key"
    if which == "a directory":
        key_file.mkdir()
    elif which == "empty":
        key_file.write_text("\n")
    elif which == "unreadable":
        if os.geteuid() == 0:
            pytest.skip("root reads a file of mode 0000")
        key_file.write_text("a-key\n")
        key_file.chmod(0)
    argv = [*command.split(), *_key_file_cases(tmp_path)[command], "--api-key-file", str(key_file)]
    with pytest.raises(SystemExit) as exit_info:
        raise SystemExit(main(argv))
    err = capsys.readouterr().err
    assert exit_info.value.code == 2, (argv, err)
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith("activeface: error: cannot read the API key file"), err
    assert str(key_file) in err


def test_the_edge_dashboard_without_a_key_is_one_line_and_exit_2(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("ACTIVEFACE_API_KEY", raising=False)
    argv = ["edge", "--controller", "static", "--server", "http://127.0.0.1:9", "--dashboard"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert (
        err
        == "activeface: error: --dashboard needs a recognize key: ACTIVEFACE_API_KEY or a file\n"
    )


@pytest.mark.parametrize("table", ["table1", "table2"])
@pytest.mark.parametrize("flag", ["--episodes", "--episodes-per-cell", "--humans"])
def test_an_evaluation_of_no_one_is_one_line_and_exit_2(
    table: str, flag: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["eval", table, flag, "0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("activeface: error: bad option: ") and err.count("\n") == 1, err
