"""Converted ONNX models in the cache directory, recorded in a manifest with sha256 sums.

``activeface models convert`` (or the server's first start) reads dlib's ``.dat`` files from the
``face-recognition-models`` package, converts them and writes ``<cache>/models/*.onnx`` plus
``manifest.json``: for each model its file, sha256, the source file and the source's sha256,
and the converter version. A model is re-converted when its file is missing or altered, its
source changed, or the converter changed. Conversion holds a file lock, so replicas starting
together convert once.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import logging
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import onnx

from activeface.digests import sha256_file
from activeface.server import model_files

logger = logging.getLogger(__name__)

#: Bump when the conversion changes what it writes, so caches are rebuilt.
CONVERTER_VERSION = 1
MANIFEST_NAME = "manifest.json"


@dataclass(frozen=True)
class ModelSource:
    name: str
    source: Path
    onnx_file: str
    build: Callable[[bytes], onnx.ModelProto]


@dataclass(frozen=True)
class ModelRecord:
    name: str
    file: str
    sha256: str
    source_file: str
    source_sha256: str
    converter_version: int
    converted_at: str
    convert_s: float


def _sources() -> list[ModelSource]:
    from activeface.server.onnx.dlib_format import read_mmod, read_resnet
    from activeface.server.onnx.export import build_detector_model, build_embedding_model

    return [
        ModelSource(
            "resnet",
            model_files.resnet_dat(),
            "dlib_face_recognition_resnet_model_v1.onnx",
            lambda data: build_embedding_model(read_resnet(data)),
        ),
        ModelSource(
            "mmod",
            model_files.mmod_dat(),
            "mmod_human_face_detector.onnx",
            lambda data: build_detector_model(read_mmod(data)),
        ),
    ]


def models_dir(cache_dir: Path) -> Path:
    return cache_dir / "models"


def read_manifest(cache_dir: Path) -> dict[str, ModelRecord]:
    path = models_dir(cache_dir) / MANIFEST_NAME
    if not path.is_file():
        return {}
    try:
        entries = json.loads(path.read_text())["models"]
        return {name: ModelRecord(**entry) for name, entry in entries.items()}
    except (ValueError, KeyError, TypeError):
        logger.warning("ignoring unreadable model manifest %s", path)
        return {}


def _is_current(record: ModelRecord | None, source: ModelSource, directory: Path) -> bool:
    if record is None or record.converter_version != CONVERTER_VERSION:
        return False
    path = directory / record.file
    return (
        path.is_file()
        and record.source_sha256 == sha256_file(source.source)
        and record.sha256 == sha256_file(path)
    )


def ensure_models(cache_dir: Path, *, force: bool = False) -> dict[str, Path]:
    """Paths of the verified ONNX models (name -> path), converting what is missing or stale."""
    directory = models_dir(cache_dir)
    directory.mkdir(parents=True, exist_ok=True)
    with (directory / ".lock").open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        manifest = read_manifest(cache_dir)
        changed = False
        for source in _sources():
            if not force and _is_current(manifest.get(source.name), source, directory):
                continue
            manifest[source.name] = _convert(source, directory)
            changed = True
        if changed:
            _write_atomically(
                directory / MANIFEST_NAME,
                json.dumps({"models": {n: asdict(r) for n, r in manifest.items()}}, indent=2),
            )
    return {name: directory / record.file for name, record in manifest.items()}


def _convert(source: ModelSource, directory: Path) -> ModelRecord:
    logger.info("converting %s to ONNX (once; cached in %s)", source.source.name, directory)
    start = time.perf_counter()
    data = source.source.read_bytes()
    model = source.build(data)
    onnx.checker.check_model(model)
    target = directory / source.onnx_file
    _write_atomically(target, model.SerializeToString())
    elapsed_s = time.perf_counter() - start
    return ModelRecord(
        name=source.name,
        file=source.onnx_file,
        sha256=sha256_file(target),
        source_file=source.source.name,
        source_sha256=hashlib.sha256(data).hexdigest(),
        converter_version=CONVERTER_VERSION,
        converted_at=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        convert_s=round(elapsed_s, 2),
    )


def _write_atomically(path: Path, content: str | bytes) -> None:
    temporary = path.with_name(path.name + ".tmp")
    data = content.encode() if isinstance(content, str) else content
    with temporary.open("wb") as handle:
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(temporary, path)
