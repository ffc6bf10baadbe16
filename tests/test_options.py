"""Every flag of every ``activeface`` subcommand comes from a field of its options model: its
name, its help (the field's description and default) and its default (None, so that the model's
own default or variable applies); and every field of the training and evaluation options has a
flag."""

from __future__ import annotations

import argparse

import pytest
from pydantic import BaseModel

from activeface.cli import build_parser
from activeface.config import field_help, flag_fields, flag_name
from activeface.training.options import EvalOptions, TrainOptions


def _leaves(
    parser: argparse.ArgumentParser, path: tuple[str, ...] = ()
) -> list[tuple[str, argparse.ArgumentParser]]:
    subparsers = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    found = [(" ".join(path), parser)] if parser.get_default("run") is not None else []
    for action in subparsers:
        for name, child in action.choices.items():
            found += _leaves(child, (*path, name))
    return found


def _models(parser: argparse.ArgumentParser) -> tuple[type[BaseModel], ...]:
    models = parser.get_default("options")
    return models if isinstance(models, tuple) else (models,)


def _arguments(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    return [
        a
        for a in parser._actions
        if not isinstance(a, argparse._HelpAction | argparse._SubParsersAction)
    ]


def test_every_flag_is_a_model_field_with_its_help_and_no_default_of_its_own() -> None:
    leaves = _leaves(build_parser())
    assert len(leaves) >= 26
    for command, parser in leaves:
        models = _models(parser)
        assert models and all(issubclass(m, BaseModel) for m in models), command
        fields = {name: f for m in models for name, f in flag_fields(m).items()}
        for action in _arguments(parser):
            assert action.dest in fields, f"{command}: {action.dest} is no field of {models}"
            field = fields[action.dest]
            assert action.help == field_help(action.dest, field), (command, action.dest)
            if action.option_strings:
                assert action.option_strings[0] == flag_name(action.dest), (command, action.dest)
                assert action.default is None, (command, action.dest)


def test_a_single_model_command_has_a_flag_for_every_field() -> None:
    for command, parser in _leaves(build_parser()):
        models = _models(parser)
        if len(models) != 1:
            continue
        dests = {a.dest for a in _arguments(parser)}
        missing = set(flag_fields(models[0])) - dests
        assert not missing, (command, missing)


def test_every_training_and_evaluation_option_can_be_set_from_the_command_line() -> None:
    leaves = dict(_leaves(build_parser()))
    for command, model, set_by_the_command in (
        ("train", TrainOptions, {"recipe"}),  # the recipe runner sets it
        ("eval table1", EvalOptions, {"table"}),  # the subcommand
    ):
        dests = {a.dest for a in _arguments(leaves[command])}
        assert set(model.model_fields) - set_by_the_command <= dests, command


def test_forwarded_flags_parse_back_to_the_values_they_were_made_from() -> None:
    """What the demo's stack and the benchmarks hand a child process: every kind of field."""
    from pathlib import Path

    from activeface.client.settings import EdgeSettings
    from activeface.config import forwarded_flags
    from activeface.sim.settings import DroneSettings

    edge = {
        "server_url": "http://127.0.0.1:9", "setup": 1, "target_confidence": 0.25,
        "zenoh_connect": ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"], "summary_path": Path("/s.jsonl"),
        "dashboard": True, "policy": None,
    }  # fmt: skip
    parsed = vars(build_parser().parse_args(["edge", *forwarded_flags(EdgeSettings, edge)]))
    assert {name: parsed[name] for name in edge} == {**edge, "summary_path": Path("/s.jsonl")}
    drone = {"human": Path("/people"), "mode": "realtime", "fps": 12.5, "zenoh_listen": ["tcp/a:1"]}
    parsed = vars(build_parser().parse_args(["sim", *forwarded_flags(DroneSettings, drone)]))
    assert {name: parsed[name] for name in drone} == drone
    # Off is said as such; a name the model lacks is the caller's bug, named at once.
    assert forwarded_flags(EdgeSettings, {"dashboard": False}) == ("--no-dashboard",)
    with pytest.raises(ValueError, match="no field 'dashbord'"):
        forwarded_flags(EdgeSettings, {"dashbord": True})
