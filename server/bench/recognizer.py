"""``activeface bench recognizer``: the ONNX backend against dlib-bin, same weights, same inputs.

Embedding: one aligned 150x150 chip. Detection: MMOD on a 640x480 frame holding one face. Both
are medians over ``runs`` calls after one warm-up call. ``embed_max_abs_diff`` is the largest
absolute difference between ONNX and dlib embeddings over chips of the shipped photos.
``--parity-frames N``: ``mmod_parity``, the detections of both on N frames of 7 sizes
(:mod:`activeface.server.onnx.parity`).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import numpy as np

from activeface.machine import describe_machine
from activeface.paths import default_cache_dir
from activeface.reporting import Progress, progress_console
from activeface.samples import framed, load_photo, to_array
from activeface.server.bench.server import IMAGE_SIZE
from activeface.server.onnx import parity
from activeface.server.onnx.model_cache import ensure_models
from activeface.server.onnx.runtime import MmodDetector
from activeface.server.recognizer import DlibBackend, OnnxBackend, Recognizer, align_chip


def _median_ms(call: Callable[[], object], runs: int, progress: Progress, label: str) -> float:
    call()  # warm-up
    times = []
    for _ in progress.track(range(runs), description=label):
        start = time.perf_counter()
        call()
        times.append((time.perf_counter() - start) * 1000.0)
    return round(statistics.median(times), 2)


def run_recognizer_benchmark(
    runs: int = 20, min_face_px: int = 0, onnx_threads: int = 0, parity_frames: int = 0
) -> dict[str, object]:
    paths = ensure_models(default_cache_dir())
    dlib_backend = DlibBackend(detector="mmod")
    onnx_backend = OnnxBackend(paths, threads=onnx_threads)
    frame = to_array(framed(load_photo("grace_hopper"), *IMAGE_SIZE))
    chips = []
    for person in ("grace_hopper", "eileen_collins"):
        image = to_array(load_photo(person))
        face = Recognizer(dlib_backend).run(image, embed=False).faces[0]
        chips.append(align_chip(image, face.detection, face.landmarks))
    diff = float(np.abs(onnx_backend.embed(chips) - dlib_backend.embed(chips)).max())
    report: dict[str, object] = {}
    with Progress(transient=True, console=progress_console()) as progress:
        report["embed_ms"] = {
            "onnx": _median_ms(lambda: onnx_backend.embed(chips[:1]), runs, progress, "embed onnx"),
            "dlib": _median_ms(lambda: dlib_backend.embed(chips[:1]), runs, progress, "embed dlib"),
        }
        report["detect_ms"] = {
            "onnx": _median_ms(lambda: onnx_backend.detect(frame), runs, progress, "mmod onnx"),
            "dlib": _median_ms(lambda: dlib_backend.detect(frame), runs, progress, "mmod dlib"),
        }
        if min_face_px:
            pruned = OnnxBackend(paths, threads=onnx_threads, min_face_px=min_face_px)
            if len(pruned.detect(frame)) != 1:
                raise RuntimeError(f"min_face_px={min_face_px} loses the benchmark face")
            report["detect_ms_onnx_min_face_px"] = {
                str(min_face_px): _median_ms(
                    lambda: pruned.detect(frame), runs, progress, "mmod onnx pruned"
                )
            }
    if parity_frames:
        exact = MmodDetector(paths["mmod"], max(1, onnx_threads), pyramid="numpy")
        frames = parity.parity_frames(parity_frames)
        report["mmod_parity"] = parity.mmod_parity(dlib_backend, onnx_backend, exact, frames)
    embed_ms = report["embed_ms"]
    detect_ms = report["detect_ms"]
    assert isinstance(embed_ms, dict) and isinstance(detect_ms, dict)
    report.update(
        {
            "embed_speedup": round(embed_ms["dlib"] / embed_ms["onnx"], 1),
            "detect_speedup": round(detect_ms["dlib"] / detect_ms["onnx"], 1),
            "embed_max_abs_diff": diff,
            "image": f"{IMAGE_SIZE[0]}x{IMAGE_SIZE[1]}",
            "runs": runs,
            "onnx_threads": onnx_threads,
            "machine": describe_machine(),
        }
    )
    return report
