"""A one-line description of the machine, recorded next to every benchmark number."""

from __future__ import annotations

import os
import platform
from pathlib import Path


def _cpu_model() -> str:
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text(errors="replace").splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def _memory_gib() -> float | None:
    meminfo = Path("/proc/meminfo")
    if meminfo.is_file():
        for line in meminfo.read_text().splitlines():
            if line.startswith("MemTotal:"):
                return int(line.split()[1]) / 1024 / 1024
    return None


def process_memory_mb(field: str = "VmRSS", pid: int | str = "self") -> float | None:
    """A memory figure of a process from ``/proc/<pid>/status``, in MiB: ``VmRSS`` (resident
    now) or ``VmHWM`` (the peak of its address space). None where there is no /proc."""
    status = Path(f"/proc/{pid}/status")
    if not status.is_file():
        return None
    for line in status.read_text().splitlines():
        if line.startswith(f"{field}:"):
            return int(line.split()[1]) / 1024
    return None


def peak_rss_mb() -> float:
    """This process's peak resident memory so far, in MiB (0.0 where the OS does not say).

    Linux: ``VmHWM``. ``getrusage``'s ``ru_maxrss`` is not used there: it survives fork and
    exec, so a child started by a large parent reports the parent's peak."""
    peak = process_memory_mb("VmHWM")
    if peak is not None:
        return peak
    try:
        import resource
    except ImportError:  # Windows
        return 0.0
    maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return maxrss / 1024 / 1024 if platform.system() == "Darwin" else maxrss / 1024  # B / KiB


def describe_machine() -> str:
    """E.g. ``"Linux x86_64, 2 cores, AMD EPYC 9B14, 23.5 GiB, Python 3.11.7"``."""
    memory = _memory_gib()
    parts = [
        f"{platform.system()} {platform.machine()}",
        f"{os.cpu_count()} cores",
        _cpu_model(),
    ]
    if memory is not None:
        parts.append(f"{memory:.1f} GiB")
    parts.append(f"Python {platform.python_version()}")
    return ", ".join(parts)


def code_commit() -> str:
    """The git commit of this checkout (``"<sha>+dirty"`` with uncommitted changes to tracked
    files), or ``"unknown"`` outside a git checkout."""
    import subprocess

    root = Path(__file__).resolve().parents[1]
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10
        )
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    if sha.returncode != 0:
        return "unknown"
    return sha.stdout.strip() + ("+dirty" if status.stdout.strip() else "")
