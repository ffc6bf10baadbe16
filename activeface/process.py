"""Child processes that the demo, benchmarks and tests start and always stop again."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType

import httpx


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free on ``host`` a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def python_argv(*args: str) -> list[str]:
    """This interpreter's command line for ``python -P args`` (``-m MODULE ...`` or
    ``-c CODE ...``): the working directory is not put on sys.path, so the source folders of a
    checkout never shadow the installed package.

    Python 3.10 has no ``-P``: there the command runs as ``-c`` code that first drops
    ``sys.path[0]`` (the working directory, for ``-c``), a module through :func:`runpy.run_module`
    as ``-m`` would.
    """
    if sys.version_info >= (3, 11):
        return [sys.executable, "-P", *args]
    option, target, *rest = args
    if option == "-m":
        target = f"import runpy; runpy.run_module({target!r}, run_name='__main__', alter_sys=True)"
    return [sys.executable, "-c", f"import sys; del sys.path[0]\n{target}", *rest]


def _die_with_parent() -> None:
    """In the child, before exec: ask Linux to SIGTERM it when its parent dies (even by
    SIGKILL), so no child outlives the demo, a benchmark or a test run."""
    if sys.platform.startswith("linux"):
        import ctypes

        pr_set_pdeathsig = 1
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGTERM)


class ChildProcess:
    """``activeface <args>`` in a child process, output appended to ``log_path``.

    :meth:`stop` sends SIGTERM, then SIGKILL after a grace period; as a context manager it always
    stops on exit. The child also gets SIGTERM if this process dies first. ``umask``: the
    child's (None: this process's).
    """

    def __init__(
        self,
        args: Sequence[str],
        log_path: Path,
        env: Mapping[str, str] | None = None,
        umask: int | None = None,
    ) -> None:
        self._args = python_argv("-m", "activeface", *args)
        self._env = {**os.environ, **(env or {})}
        self.log_path = log_path
        self._umask = -1 if umask is None else umask
        self._process: subprocess.Popen[bytes] | None = None

    @property
    def pid(self) -> int:
        assert self._process is not None, "the process is not running"
        return self._process.pid

    @property
    def returncode(self) -> int | None:
        """None while it runs (or before it started)."""
        return None if self._process is None else self._process.poll()

    def start(self) -> ChildProcess:
        """Start the child (again after it ended); RuntimeError while it runs: a second child
        would be left behind (``with`` starts it too)."""
        if self.returncode is None and self._process is not None:
            raise RuntimeError(f"{self._args[-1]!r}: already running (pid {self._process.pid})")
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with self.log_path.open("ab") as log:
            self._process = subprocess.Popen(
                self._args,
                env=self._env,
                stdout=log,
                stderr=subprocess.STDOUT,
                preexec_fn=_die_with_parent,
                umask=self._umask,
            )
        return self

    def wait(self, timeout_s: float | None = None) -> int:
        """The exit status; raises subprocess.TimeoutExpired after ``timeout_s``."""
        assert self._process is not None, "the process was not started"
        return self._process.wait(timeout=timeout_s)

    def kill(self) -> None:
        """SIGKILL, as a crash would: no shutdown handlers run."""
        if self._process is not None and self._process.poll() is None:
            self._process.send_signal(signal.SIGKILL)
            self._process.wait()

    def stop(self, grace_s: float = 5.0) -> None:
        if self._process is None or self._process.poll() is not None:
            return
        self._process.terminate()
        try:
            self._process.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            self.kill()

    def __enter__(self) -> ChildProcess:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()


class ServerProcess(ChildProcess):
    """``activeface server`` in a child process on loopback; :meth:`start` waits for ``/readyz``."""

    def __init__(
        self,
        data_dir: Path,
        *,
        port: int | None = None,
        extra_args: Sequence[str] = (),
        env: Mapping[str, str] | None = None,
        ready_timeout_s: float = 120.0,
        log_path: Path | None = None,
        umask: int | None = None,
    ) -> None:
        self.host = "127.0.0.1"
        self.port = port or free_port(self.host)
        self.data_dir = data_dir
        args = [
            "server", "--host", self.host, "--port", str(self.port), "--data-dir", str(data_dir),
            *extra_args,
        ]  # fmt: skip
        super().__init__(args, log_path or data_dir / "server.log", env, umask)
        self._ready_timeout_s = ready_timeout_s

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def start(self) -> ServerProcess:
        # The data dir is the server's to make (0700); a log inside it makes it here first.
        super().start()
        self._wait_ready()
        return self

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + self._ready_timeout_s
        while time.monotonic() < deadline:
            if self.returncode is not None:
                raise RuntimeError(f"the server exited with {self.returncode}; see {self.log_path}")
            try:
                if httpx.get(f"{self.url}/readyz", timeout=1.0).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        self.stop()
        raise TimeoutError(f"the server was not ready within {self._ready_timeout_s} s")

    def __enter__(self) -> ServerProcess:
        return self.start()
