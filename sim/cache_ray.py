"""Cache builds on a Ray cluster: the rows of a render cache as tasks of ``workers`` actors.

Each actor is a :class:`~activeface.sim.render_cache.RowBuilder` (one world, and a recognizer
once needed) holding one CPU; rows go to whichever actor is free and come back as row-file bytes
and recognitions, which the calling process writes (so only it needs the cache directory). The
actors read the people's files at the manifest's paths: every node needs them there (a shared
filesystem, or ``activeface humans build`` of the same seed on each node; each actor checks their
sha256 before it renders) and the same activeface installation. See docs/training.md.
"""

from __future__ import annotations

import logging
import os
import socket
import tempfile
from collections.abc import Iterator
from typing import Any

import numpy as np
from numpy.typing import NDArray

from activeface.errors import ActivefaceError
from activeface.sim.render_cache import CacheSpec, RowBuilder, RowJob, RowResult


class RayUnavailable(ActivefaceError, RuntimeError):
    """Ray is not installed, or its cluster cannot be reached."""


def ray_rows(
    address: str,
    spec: CacheSpec,
    gallery: NDArray[np.float32],
    workers: int,
    jobs: list[RowJob],
) -> Iterator[RowResult]:
    """Build ``jobs`` on ``workers`` actors of the Ray cluster at ``address`` (``host:port`` of
    its head, or ``auto``), as each lands."""
    try:
        import ray
        from ray.util import ActorPool
    except ImportError:
        raise RayUnavailable(
            "--ray needs Ray: pip install 'activeface[train]' (or ray) on every node"
        ) from None
    _check_reachable(address)
    # Ray puts the driver's current directory first on its workers' sys.path. From the
    # repository's root that is the source folder activeface/ (the core alone), which would
    # shadow the installed package: connect from a directory that holds no code.
    working_dir = os.getcwd()
    os.chdir(tempfile.gettempdir())
    try:
        ray.init(address=address, logging_level=logging.ERROR, log_to_driver=False)
    except (ConnectionError, RuntimeError, ValueError) as error:
        raise RayUnavailable(f"cannot connect to the Ray cluster at {address}: {error}") from None
    finally:
        os.chdir(working_dir)
    try:
        actor = ray.remote(num_cpus=1)(RowBuilder)
        spec_json = spec.to_json()
        builders = [actor.remote(spec_json, gallery, 1) for _ in range(workers)]
        pool = ActorPool(builders)

        def submit(builder: Any, job: RowJob) -> Any:
            return builder.build_row.remote(*job)

        yield from pool.map_unordered(submit, jobs)
    finally:
        ray.shutdown()


#: Seconds to wait for the head's port to accept a connection (Ray itself retries for minutes).
CONNECT_TIMEOUT_S = 5.0


def _check_reachable(address: str) -> None:
    """Fail fast, in one line, when a ``host:port`` head does not accept connections."""
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        return  # "auto", or a form Ray resolves itself
    try:
        socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as error:
        raise RayUnavailable(f"cannot connect to the Ray cluster at {address}: {error}") from None
