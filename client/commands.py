"""``activeface gallery …``, ``activeface identify`` and ``activeface demo``, all over HTTP.

``gallery copy`` (store to store, no HTTP) is the server's: its registration is
:func:`activeface.server.commands.register_gallery_copy`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def register(subparsers: Any, bench_subparsers: Any) -> None:
    from activeface.client.settings import (
        ClientSettings,
        DeleteOptions,
        DemoSettings,
        EnrollOptions,
        IdentifyOptions,
    )
    from activeface.config import add_command

    gallery = subparsers.add_parser("gallery", help="manage the recognition service's gallery")
    actions = gallery.add_subparsers(dest="gallery_action", required=True, metavar="ACTION")
    for action, model, help_text in (
        ("enroll", EnrollOptions, "enroll NAME from one or more images"),
        ("list", ClientSettings, "list enrolled identities"),
        ("delete", DeleteOptions, "delete an identity by id"),
    ):
        add_command(actions, action, help_text, run_gallery, model)
    from activeface.server.commands import register_gallery_copy

    register_gallery_copy(actions)
    add_command(
        subparsers, "identify", "identify the faces in an image", run_identify, IdentifyOptions
    )
    add_command(
        subparsers, "demo",
        "server + simulated drone + edge over Zenoh: fly missions, print a table",
        run_demo, DemoSettings,
    )  # fmt: skip

    _register_edge(subparsers)


def _register_edge(subparsers: Any) -> None:
    from activeface.client.settings import EdgeSettings
    from activeface.config import add_command

    add_command(
        subparsers, "edge",
        "the edge process: Zenoh frames -> controller -> commands; recognize on stay",
        run_edge, EdgeSettings,
    )  # fmt: skip


def run_edge(args: argparse.Namespace) -> int:
    import json

    from activeface.client.edge import NO_FRAMES_EXIT_CODE, serve
    from activeface.client.settings import EdgeSettings
    from activeface.config import options_from_args

    # A setting that cannot work (a bad policy, no key, ...) is an ActivefaceError: one line.
    summaries = serve(options_from_args(EdgeSettings, args))
    print(json.dumps({"missions": summaries}))
    # A supervisor tells "no drone to fly" from missions flown (docs/edge.md, Exit status).
    if any(summary["end_reason"] == "frame_timeout" for summary in summaries):
        return NO_FRAMES_EXIT_CODE
    return 0


def _client(args: argparse.Namespace) -> Any:
    from activeface.client.http import RecognitionClient
    from activeface.client.settings import ClientSettings
    from activeface.config import options_from_args

    settings = options_from_args(ClientSettings, args)
    return RecognitionClient(
        settings.server_url, api_key=settings.resolve_api_key(), timeout_s=settings.timeout_s
    )


def _readable(images: list[Path]) -> list[Path]:
    """``images``, each a readable file, checked before the service is asked."""
    from activeface.errors import CommandError

    for image in images:
        if not image.is_file():
            raise CommandError(f"cannot read {image}: no such file")
    return images


def run_gallery(args: argparse.Namespace) -> int:
    if args.gallery_action == "enroll":
        _readable(args.images)
    with _client(args) as client:
        if args.gallery_action == "enroll":
            identity = client.enroll(args.name, args.images)
            print(identity.model_dump_json())
        elif args.gallery_action == "list":
            print(json.dumps([i.model_dump(mode="json") for i in client.list_identities()]))
        else:
            client.delete_identity(args.identity_id)
            print(json.dumps({"deleted": args.identity_id}))
    return 0


def run_identify(args: argparse.Namespace) -> int:
    _readable([args.image])
    with _client(args) as client:
        print(client.identify(args.image).model_dump_json())
    return 0


def run_demo(args: argparse.Namespace) -> int:
    from activeface.client.demo import run
    from activeface.client.settings import DemoSettings
    from activeface.config import options_from_args

    return run(options_from_args(DemoSettings, args))
