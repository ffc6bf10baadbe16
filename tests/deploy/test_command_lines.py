"""Every command line in deploy/ (compose, systemd) through the real CLI parser, and every
``ACTIVEFACE_*`` variable named anywhere through the settings classes."""

from __future__ import annotations

import re
import shlex
from dataclasses import dataclass
from pathlib import Path

import pytest
from deploy_files import (
    DEPLOY,
    DOCKERFILES,
    DOCS,
    ENV_FILES,
    REPO,
    UNITS,
    clean_env,
    compose_services,
    dockerfile_of,
    env_names,
    image_argv,
    interpolate,
    parse_dockerfile,
    settings_types,
    substitute,
    systemd_values,
    unit_env_file,
)


@dataclass
class CommandLine:
    origin: str
    argv: list[str]
    env: dict[str, str]


def _read_env_file(path: Path, examples: bool) -> dict[str, str]:
    """KEY=value lines, quoted the way systemd reads them (shell-like); with ``examples``, the
    commented-out ``#KEY=value`` lines too."""
    env: dict[str, str] = {}
    for line in path.read_text().splitlines():
        text = line.strip()
        if text.startswith("#"):
            example = text.lstrip("#").strip()
            if not (examples and re.match(r"[A-Z_][A-Z0-9_]*=", example)):
                continue
            text = example
        if not text:
            continue
        name, sep, raw = text.partition("=")
        assert sep and re.fullmatch(r"[A-Z_][A-Z0-9_]*", name), f"{path.name}: {line!r}"
        words = shlex.split(raw)
        assert len(words) <= 1, f"{path.name}: quote values with spaces: {line!r}"
        env[name] = words[0] if words else ""
    return env


def _command_lines() -> list[CommandLine]:
    lines: list[CommandLine] = []
    for path in DOCKERFILES:
        dockerfile = parse_dockerfile(path)
        lines.append(CommandLine(f"{path.name} CMD", image_argv(dockerfile), dockerfile.env()))
        for stage in dockerfile.stages:
            args = {**dockerfile.global_args, **stage.args}
            for run in stage.all("RUN"):
                for part in re.split(r"&&|;", run):
                    words = shlex.split(substitute(part, args))
                    if words and words[0] == "activeface":
                        lines.append(CommandLine(f"{path.name} RUN", words, {}))
    for name, service in compose_services().items():
        if "build" in service:
            dockerfile = dockerfile_of(service)
            environment = {k: interpolate(v) for k, v in service.get("environment", {}).items()}
            env = {**dockerfile.env(), **environment}
            argv = image_argv(dockerfile, service.get("command"))
            lines.append(CommandLine(f"compose {name}", argv, env))
    for unit in UNITS:
        (exec_start,) = systemd_values(unit, "ExecStart")
        argv = shlex.split(exec_start)
        assert Path(argv[0]).name == "activeface", exec_start
        env = _read_env_file(unit_env_file(unit), examples=False)
        lines.append(CommandLine(unit.name, ["activeface", *argv[1:]], env))
    return lines


COMMAND_LINES = _command_lines()


@pytest.mark.parametrize("line", COMMAND_LINES, ids=lambda c: f"{c.origin}: {' '.join(c.argv)}")
def test_command_line_is_accepted_by_the_cli(
    line: CommandLine, monkeypatch: pytest.MonkeyPatch
) -> None:
    from activeface.cli import build_parser
    from activeface.config import options_from_args

    assert line.argv[0] == "activeface"
    try:
        args = build_parser().parse_args(line.argv[1:])
    except SystemExit as error:
        pytest.fail(f"the CLI refused {line.argv}: exit {error.code}")
    assert callable(args.run)
    settings_type = settings_types().get(args.command)
    if settings_type is None or getattr(args, "sim_action", None) is not None:
        return
    # Settings are built from the environment the process gets, then the flags, as it does.
    clean_env(monkeypatch)
    unknown = {n for n in line.env if n.startswith("ACTIVEFACE_")} - env_names(settings_type)
    assert not unknown, f"not fields of {settings_type.__name__}: {sorted(unknown)}"
    for name, value in line.env.items():
        monkeypatch.setenv(name, value)
    options_from_args(settings_type, args)


def test_the_command_lines_cover_every_process() -> None:
    commands = {(c.origin.split()[0], c.argv[1]) for c in COMMAND_LINES}
    for process in ("server", "edge", "sim"):
        assert ("compose", process) in commands
        assert (f"{process}.Dockerfile", process) in commands
    for process in ("edge", "camera", "mavlink"):
        assert (f"activeface-{process}.service", process) in commands


@pytest.mark.parametrize("path", ENV_FILES, ids=lambda p: p.name)
def test_env_file_values_are_valid_settings(path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (unit,) = [u for u in UNITS if unit_env_file(u) == path]
    (exec_start,) = systemd_values(unit, "ExecStart")
    settings_type = settings_types()[shlex.split(exec_start)[1]]
    clean_env(monkeypatch)
    env = _read_env_file(path, examples=True)
    assert env, f"{path.name} sets nothing"
    unknown = set(env) - env_names(settings_type)
    assert not unknown, f"not fields of {settings_type.__name__}: {sorted(unknown)}"
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    settings = settings_type()
    for name in env:
        field_name = name.removeprefix("ACTIVEFACE_").lower()
        assert field_name in settings.model_fields_set, f"{name} was not read"


def test_every_activeface_variable_named_anywhere_is_a_setting() -> None:
    known = set().union(*(env_names(t) for t in settings_types().values()))
    files = [p for p in DEPLOY.rglob("*") if p.is_file() and "__pycache__" not in p.parts]
    files.append(DOCS)
    for path in files:
        named = set(re.findall(r"\bACTIVEFACE_[A-Z0-9_]+\b", path.read_text()))
        assert named <= known, f"{path.relative_to(REPO)}: {sorted(named - known)}"
