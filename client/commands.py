"""``activeface gallery …``, ``activeface identify`` and ``activeface demo`` (all over HTTP)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def _add_server_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--server", dest="server_url", default=None, help="service URL (http://127.0.0.1:8000)"
    )
    parser.add_argument(
        "--api-key-file", dest="api_key_file", type=Path, default=None,
        help="file with the gallery key (else ACTIVEFACE_API_KEY, else the local server's key)",
    )  # fmt: skip


def register(subparsers: Any, bench_subparsers: Any) -> None:
    gallery = subparsers.add_parser("gallery", help="manage the recognition service's gallery")
    actions = gallery.add_subparsers(dest="gallery_action", required=True, metavar="ACTION")
    enroll = actions.add_parser("enroll", help="enroll NAME from one or more images")
    enroll.add_argument("name")
    enroll.add_argument("images", nargs="+", type=Path)
    listing = actions.add_parser("list", help="list enrolled identities")
    delete = actions.add_parser("delete", help="delete an identity by id")
    delete.add_argument("identity_id")
    for parser in (enroll, listing, delete):
        _add_server_flags(parser)
        parser.set_defaults(run=run_gallery)

    identify = subparsers.add_parser("identify", help="identify the faces in an image")
    identify.add_argument("image", type=Path)
    _add_server_flags(identify)
    identify.set_defaults(run=run_identify)

    demo = subparsers.add_parser(
        "demo",
        help="server + simulated drone + edge over Zenoh: fly missions, print a table",
    )
    demo.add_argument("--episodes", type=int, help="missions to fly (3)")
    demo.add_argument("--humans", type=int, help="people generated and enrolled (4)")
    demo.add_argument("--humans-seed", dest="humans_seed", type=int, help="people seed (21)")
    demo.add_argument("--people-dir", dest="people_dir", type=Path, help="existing people root")
    demo.add_argument("--setup", type=int, choices=[1, 2], help="1: distance only (default)")
    demo.add_argument("--controller", choices=["policy", "rule", "rule-paper", "static"])
    demo.add_argument("--policy", type=Path, help="default: models/policy-setup<N>.onnx")
    demo.add_argument("--min-distance-m", dest="min_distance_m", type=float)
    demo.add_argument("--max-distance-m", dest="max_distance_m", type=float)
    demo.add_argument("--max-steps", dest="max_steps", type=int, help="commands per mission")
    demo.add_argument("--target-confidence", dest="target_confidence", type=float)
    demo.add_argument("--fps", type=float, help="the sim's frame rate (10)")
    demo.add_argument("--seed", type=int, help="missions: who and from where (0)")
    demo.add_argument("--port", type=int, help="server port (default: a free one)")
    demo.add_argument("--log-dir", dest="log_dir", type=Path, help="keep the child logs here")
    demo.add_argument("--json", dest="json_path", type=Path, help="write the results")
    demo.set_defaults(run=run_demo)

    _register_edge(subparsers)


def _register_edge(subparsers: Any) -> None:
    from activeface.zenoh_session import add_zenoh_flags

    edge = subparsers.add_parser(
        "edge", help="the edge process: Zenoh frames -> controller -> commands; recognise on stay"
    )
    edge.add_argument("--drone", help="drone id")
    edge.add_argument("--controller", choices=["policy", "rule", "rule-paper", "static"])
    edge.add_argument("--policy", type=Path, help="exported policy .onnx (model card beside it)")
    edge.add_argument("--setup", type=int, choices=[1, 2], help="rule/static controllers")
    edge.add_argument("--server", dest="server_url", help="recognition service URL")
    edge.add_argument("--target", help="identity the mission looks for (default: anyone)")
    edge.add_argument("--target-confidence", dest="target_confidence", type=float)
    edge.add_argument("--max-steps", dest="max_steps", type=int, help="commands per mission")
    edge.add_argument("--missions", type=int, help="missions to fly (0: forever)")
    edge.add_argument("--onnx-threads", dest="onnx_threads", type=int)
    edge.add_argument("--onnx-provider", dest="onnx_providers", action="append", metavar="PROVIDER")
    edge.add_argument("--metrics-port", dest="metrics_port", type=int, help="Prometheus port")
    edge.add_argument("--summary", dest="summary_path", type=Path, help="JSON lines per mission")
    edge.add_argument(
        "--max-frame-pixels", dest="max_frame_pixels", type=int,
        help="larger frames are dropped before decoding (default 3840x2160)",
    )  # fmt: skip
    edge.add_argument(
        "--upload-encoding", dest="upload_encoding", choices=["jpeg", "png"],
        help="recognition images to the service: jpeg q90 (default) or lossless png",
    )  # fmt: skip
    edge.add_argument(
        "--dashboard", action="store_const", const=True, default=None,
        help="feed the server's /dashboard (needs the gallery key)",
    )  # fmt: skip
    edge.add_argument("--api-key-file", dest="api_key_file", type=Path, help="gallery key file")
    add_zenoh_flags(edge)
    edge.set_defaults(run=run_edge)


def run_edge(args: argparse.Namespace) -> int:
    import json

    from activeface.client.edge import EdgeSettings, serve
    from activeface.config import settings_from_args
    from activeface.errors import CommandError

    try:
        summaries = serve(settings_from_args(EdgeSettings, args))
    except ValueError as error:  # a setting that cannot work (no policy, no key, …)
        raise CommandError(str(error)) from None
    print(json.dumps({"missions": summaries}))
    return 0


def _client(args: argparse.Namespace) -> Any:
    from activeface.client.http import RecognitionClient
    from activeface.client.settings import ClientSettings
    from activeface.config import settings_from_args

    settings = settings_from_args(ClientSettings, args)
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
    from activeface.client.demo import DemoSettings, run
    from activeface.config import settings_from_args

    return run(settings_from_args(DemoSettings, args))
