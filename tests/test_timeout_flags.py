"""Every ``--*-timeout-s`` flag of every command has a test that waits for it to fire and checks
what follows (docs: "Timeouts do what their help says"). A new timeout flag fails here until
its test is named in :data:`TESTS`."""

from __future__ import annotations

import argparse
import ast
from pathlib import Path

from activeface.cli import build_parser

TESTS_DIR = Path(__file__).resolve().parent

TESTS: dict[tuple[str, str], str] = {
    ("server", "--queue-timeout-s"):
        "server/test_timeouts.py::test_a_request_waiting_past_queue_timeout_gets_503_overloaded",
    ("server", "--header-timeout-s"):
        "server/test_http_limits.py::test_a_head_that_never_completes_is_408_after_the_timeout",
    ("server", "--body-timeout-s"):
        "server/test_http_limits.py::test_a_stalled_body_is_408_and_closed_after_the_timeout",
    ("server", "--shutdown-timeout-s"):
        "server/test_timeouts.py::test_sigterm_cancels_requests_still_running_after_shutdown_timeout",
    ("server", "--keep-alive-timeout-s"):
        "server/test_timeouts.py::test_an_idle_keep_alive_connection_is_closed_after_keep_alive_timeout",
    **{
        (command, "--timeout-s"):
            "client/test_http_client.py::test_timeout_s_ends_each_request_a_silent_service_never_answers"
        for command in ("gallery enroll", "gallery list", "gallery delete", "identify")
    },
    ("edge", "--frame-timeout-s"):
        "client/test_edge.py::test_an_edge_without_frames_gives_up_after_frame_timeout_and_exits_3",
    ("edge", "--hires-timeout-s"):
        "client/test_edge.py::test_a_hires_query_nobody_answers_falls_back_to_the_frame_after_hires_timeout",
    ("edge", "--http-timeout-s"):
        "client/test_edge.py::test_a_service_that_never_answers_is_an_outage_after_http_timeout",
    ("camera", "--open-timeout-s"):
        "robots/test_camera.py::test_a_stream_that_never_answers_is_one_line_and_exit_2_after_open_timeout",
    ("camera", "--read-timeout-s"):
        "robots/test_camera.py::test_a_stream_that_stalls_is_reopened_after_read_timeout",
    ("mavlink", "--connect-timeout-s"):
        "robots/test_mavlink.py::test_an_unusable_connect_url_is_one_line_and_exit_2",
    ("mavlink", "--cmd-timeout-s"):
        "robots/test_mavlink.py::test_holds_after_the_command_timeout_and_resumes",
    ("mavlink", "--heartbeat-timeout-s"):
        "robots/test_mavlink.py::test_holds_while_the_heartbeat_is_lost",
    ("ros2", "--cmd-timeout-s"):
        "robots/test_ros2.py::test_commands_become_twist_steps_then_a_timeout_zero",
}  # fmt: skip
"""(command, flag) -> the test (path under tests/ :: function) that waits for it to fire."""


def _timeout_flags() -> set[tuple[str, str]]:
    found: set[tuple[str, str]] = set()

    def walk(parser: argparse.ArgumentParser, path: tuple[str, ...]) -> None:
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, child in action.choices.items():
                    walk(child, (*path, name))
            for flag in action.option_strings:
                if flag.endswith("timeout-s"):
                    found.add((" ".join(path), flag))

    walk(build_parser(), ())
    return found


def test_every_timeout_flag_has_a_test_that_waits_for_it() -> None:
    assert _timeout_flags() == set(TESTS)
    for (command, flag), test in TESTS.items():
        path, _, name = test.partition("::")
        tree = ast.parse((TESTS_DIR / path).read_text())
        defined = {n.name for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)}
        assert name in defined, f"{command} {flag}: no {name} in tests/{path}"
