"""``make test-fast``'s promise (tests/no_processes.py): no fixture that starts a process is
reachable from a test it selects, and the guard that enforces it really refuses."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from no_processes import PROCESS_FIXTURES, SLOW_FIXTURES

from activeface.process import python_argv

TESTS = Path(__file__).resolve().parent
#: What a fixture calls or builds when it starts a process or generated people.
STARTERS = frozenset({
    "ServerProcess", "ChildProcess", "PostgresCluster", "subprocess", "Popen", "run_tool",
    "build_people", "webdriver", "multiprocessing", "LocalStack",
})  # fmt: skip


def _marks(module: ast.Module) -> set[str]:
    """The marks of a module's ``pytestmark`` (``pytest.mark.x`` or a list of them)."""
    for node in module.body:
        if isinstance(node, ast.Assign) and any(
            isinstance(t, ast.Name) and t.id == "pytestmark" for t in node.targets
        ):
            return {n.attr for n in ast.walk(node.value) if isinstance(n, ast.Attribute)}
    return set()


def _is_fixture(function: ast.FunctionDef) -> bool:
    return any("fixture" in ast.unparse(decorator) for decorator in function.decorator_list)


def _calls(function: ast.FunctionDef) -> set[str]:
    """The names a function calls (``f(...)``, ``a.f(...)``, ``a.f.g(...)``: every part)."""
    called = set()
    for node in ast.walk(function):
        if isinstance(node, ast.Call):
            called |= {n.id for n in ast.walk(node.func) if isinstance(n, ast.Name)}
            called |= {n.attr for n in ast.walk(node.func) if isinstance(n, ast.Attribute)}
    return called


def _fixtures_that_start_something() -> dict[str, str]:
    """Fixture name -> where, for every fixture under tests/ whose body calls a starter, outside
    modules that are integration or slow as a whole."""
    found = {}
    for path in sorted(TESTS.rglob("*.py")):
        module = ast.parse(path.read_text())
        if _marks(module) & {"integration", "slow"}:
            continue
        for node in ast.walk(module):
            fixture = isinstance(node, ast.FunctionDef) and _is_fixture(node)
            if fixture and _calls(node) & STARTERS:  # type: ignore[arg-type]
                found[node.name] = f"{path.relative_to(TESTS)}:{node.lineno}"  # type: ignore[attr-defined]
    return found


def test_every_fixture_that_starts_a_process_marks_its_tests() -> None:
    found = _fixtures_that_start_something()
    assert {"server", "postgres_cluster", "people"} <= set(found), found
    unlisted = {name: where for name, where in found.items()
                if name not in PROCESS_FIXTURES | SLOW_FIXTURES}  # fmt: skip
    assert not unlisted, f"add to tests/no_processes.py's lists: {unlisted}"


def test_the_tests_that_reach_a_process_fixture_are_marked(request: pytest.FixtureRequest) -> None:
    """In this very run: every collected test reaching a listed fixture carries the mark."""
    items = request.session.items
    reaching = [item for item in items if set(getattr(item, "fixturenames", ())) & PROCESS_FIXTURES]
    if not reaching:
        pytest.skip("run alone: no test reaching a process fixture was collected with it")
    for item in reaching:
        assert item.get_closest_marker("integration") is not None, item.nodeid


@pytest.mark.integration  # starts a process: the guard is tried in a child of its own
@pytest.mark.parametrize(
    "start",
    [
        "subprocess.run(['true'])",
        "os.fork()",
        "multiprocessing.get_context('spawn').Process(target=print).start()",
        "multiprocessing.get_context('fork').Process(target=print).start()",
        "socket.create_server(('127.0.0.1', 0))",
    ],
)
def test_the_guard_refuses_every_way_to_start_a_process_or_a_server(start: str) -> None:
    script = textwrap.dedent(f"""
        import multiprocessing, os, socket, subprocess, sys
        sys.path.insert(0, {str(TESTS)!r})
        from no_processes import ProcessRefused, refuse_processes
        refuse_processes()
        try:
            {start}
        except ProcessRefused:
            print("refused")
    """)
    done = subprocess.run(python_argv("-c", script), capture_output=True, text=True, timeout=60)
    assert done.stdout.strip() == "refused", done.stdout + done.stderr[-2000:]


@pytest.mark.integration  # starts pytest in a child process
def test_make_test_fast_selects_nothing_that_reaches_a_process_fixture(tmp_path: Path) -> None:
    """The quick suite's own selection, collected as `make test-fast` collects it: each test's
    fixtures (its whole closure, as pytest resolved it) listed by a plugin of the test's."""
    plugin = tmp_path / "list_fixtures.py"
    plugin.write_text(
        textwrap.dedent("""
        def pytest_collection_finish(session):
            import os

            with open(os.environ["FIXTURES_OUT"], "w") as out:
                for item in session.items:
                    out.write(item.nodeid + "\\t" + " ".join(item.fixturenames) + "\\n")
    """)
    )
    done = subprocess.run(
        # pytest's own script: `python -m pytest` would put the checkout's folders on sys.path.
        [str(Path(sys.executable).parent / "pytest"), "--collect-only", "-q", "-p", "list_fixtures",
         "-m", "not integration and not slow", "--no-processes", "-p", "no:cacheprovider",
         str(TESTS)],
        capture_output=True, text=True, timeout=300, cwd=TESTS.parent,
        env={**os.environ, "PYTHONPATH": str(tmp_path), "FIXTURES_OUT": str(tmp_path / "out.txt")},
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    lines = (tmp_path / "out.txt").read_text().splitlines()
    assert len(lines) > 300  # the quick suite is most of the unit tests
    for line in lines:
        nodeid, fixtures = line.split("\t")
        assert not set(fixtures.split()) & (PROCESS_FIXTURES | SLOW_FIXTURES), nodeid
