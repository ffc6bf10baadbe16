"""The demo of what works end to end so far: the recognition service over real HTTP.

It starts ``activeface server`` on loopback with a temporary SQLite gallery, enrolls Grace Hopper
from one photo, then identifies (1) a different image of her (re-framed, mirrored, tilted, relit)
and (2) a stranger (Eileen Collins), and prints what the service answered.
"""

from __future__ import annotations

import json
import secrets
import tempfile
from pathlib import Path

from rich.console import Console
from rich.table import Table

from activeface.client.http import RecognitionClient
from activeface.process import ServerProcess
from activeface.samples import load_photo, to_jpeg, variant


def run(detector: str = "mmod", json_path: Path | None = None) -> int:
    console = Console()
    api_key = secrets.token_urlsafe(16)
    queries = {
        "grace_hopper (another image)": (
            "grace_hopper",
            to_jpeg(variant(load_photo("grace_hopper"))),
        ),
        "eileen_collins (not enrolled)": (None, to_jpeg(load_photo("eileen_collins"))),
    }
    rows: list[dict[str, object]] = []
    with tempfile.TemporaryDirectory(prefix="activeface-demo-") as data_dir:
        with console.status("starting the recognition server (loading dlib models)…"):
            server = ServerProcess(
                Path(data_dir),
                extra_args=["--detector", detector],
                env={"ACTIVEFACE_API_KEY": api_key},
            ).start()
        try:
            with RecognitionClient(server.url, api_key=api_key, timeout_s=120.0) as client:
                ready = client.ready()
                with console.status("enrolling grace_hopper from one photo…"):
                    identity = client.enroll("grace_hopper", [to_jpeg(load_photo("grace_hopper"))])
                console.print(f"enrolled [bold]{identity.name}[/bold] (id {identity.id})")
                for label, (expected, image) in queries.items():
                    with console.status(f"identifying {label}…"):
                        result = client.identify(image)
                    face = result.faces[0] if result.faces else None
                    rows.append(
                        {
                            "query": label,
                            "expected": expected,
                            "identity": face.identity if face else None,
                            "distance": face.distance if face else None,
                            "confidence": face.confidence if face else 0.0,
                            "total_ms": result.timing_ms.total,
                            "correct": (face.identity if face else None) == expected,
                        }
                    )
        finally:
            server.stop()
    table = Table(
        title=f"activeface recognition service ({ready.backend} backend, {ready.detector} detector)"
    )
    for column in ("query", "recognised as", "distance", "confidence", "server ms", "correct"):
        table.add_column(column)
    for row in rows:
        distance = row["distance"]
        table.add_row(
            str(row["query"]),
            str(row["identity"]),
            f"{distance:.3f}" if isinstance(distance, float) else "-",
            f"{row['confidence']:.3f}",
            f"{row['total_ms']:.0f}",
            "yes" if row["correct"] else "NO",
        )
    console.print(table)
    if json_path is not None:
        json_path.write_text(json.dumps(rows, indent=2))
    return 0 if all(row["correct"] for row in rows) else 1
