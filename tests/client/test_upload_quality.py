"""The JPEG quality of the edge's recognition uploads: fewer bytes at a lower quality, still a
decodable image of the fitted size; the setting's 1-100 bound; the edge really sends it."""

from __future__ import annotations

import io

import httpx
import numpy as np
import pytest
from PIL import Image
from pydantic import ValidationError

from activeface.cli import main
from activeface.client.controllers import StaticController
from activeface.client.edge import EdgeNode, MissionSummary
from activeface.client.http import RecognitionClient, UploadDoesNotFit, fitted_upload
from activeface.client.settings import EdgeSettings
from activeface.process import free_port
from activeface.protocol import FrameInfo
from activeface.samples import framed, load_photo, to_array
from activeface.server.schemas import UploadLimits
from activeface.zenoh_session import ZenohSettings, open_session

LIMITS = UploadLimits(max_body_bytes=10 << 20, max_pixels=640 * 480, detect_max_pixels=640 * 480)


def _photo() -> np.ndarray:
    return to_array(framed(load_photo("grace_hopper"), 1024, 768))


def _decoded(data: bytes) -> Image.Image:
    image = Image.open(io.BytesIO(data))
    image.load()
    return image


def test_a_lower_quality_gives_fewer_bytes_that_still_decode() -> None:
    sizes = {}
    for quality in (95, 90, 50, 10):
        data = fitted_upload(_photo(), LIMITS, "jpeg", quality)
        image = _decoded(data)
        assert (image.format, image.size) == ("JPEG", (640, 480))  # scaled to max_pixels
        sizes[quality] = len(data)
    assert sizes[95] > sizes[90] > sizes[50] > sizes[10], sizes
    assert sizes[10] < sizes[90] / 3, sizes


def test_a_quality_outside_1_to_100_is_refused() -> None:
    for quality in (0, 101):
        with pytest.raises(ValueError, match="quality"):
            fitted_upload(_photo(), LIMITS, "jpeg", quality)
        with pytest.raises(ValidationError, match="upload_jpeg_quality"):
            EdgeSettings(upload_jpeg_quality=quality)
    assert EdgeSettings(upload_jpeg_quality=1).upload_jpeg_quality == 1
    assert EdgeSettings().upload_jpeg_quality == 90


def test_an_image_that_fits_no_body_limit_is_a_typed_error() -> None:
    # A 2 KB body: not even a 64 px JPEG of a photo fits; the edge counts it as refused.
    tiny = LIMITS.model_copy(update={"max_body_bytes": 2_000})
    with pytest.raises(UploadDoesNotFit, match="2000 bytes"):
        fitted_upload(_photo(), tiny, "png", 90)


@pytest.mark.parametrize(
    ("argv", "env"),
    [
        (["edge", "--upload-jpeg-quality", "0"], {}),
        (["edge", "--upload-jpeg-quality", "high"], {}),
        (["edge"], {"ACTIVEFACE_UPLOAD_JPEG_QUALITY": "101"}),
    ],
    ids=["flag-0", "flag-word", "env-101"],
)
def test_a_bad_quality_is_one_line_and_exit_code_2(
    argv: list[str],
    env: dict[str, str],
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    with pytest.raises(SystemExit) as exit_info:
        raise SystemExit(main(argv))
    err = capsys.readouterr().err
    assert exit_info.value.code == 2, err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert "upload_jpeg_quality" in err or "upload-jpeg-quality" in err, err


class _FakeService:
    """A fake recognition service for this unit test of the edge: /readyz with ``LIMITS``, and
    ``/v1/identify`` refused with 422 after keeping the uploaded body."""

    def __init__(self) -> None:
        self.uploads: list[bytes] = []

    def __call__(self, request: httpx.Request) -> httpx.Response:
        if request.url.path == "/readyz":
            ready = {"status": "ready", "model": "m", "detector": "d", "backend": "b",
                     "identities": 0, "limits": LIMITS.model_dump()}  # fmt: skip
            return httpx.Response(200, json=ready)
        self.uploads.append(request.read())
        return httpx.Response(422, json={"error": {"code": "no_face", "message": "test"}})


def test_the_edge_uploads_at_its_configured_quality() -> None:
    """The edge's own recognition path (no drone answers camera/hires, so the policy frame is
    sent) encodes at ``upload_jpeg_quality``."""
    service = _FakeService()
    frame = _photo()
    info = FrameInfo(frame_id=1, width=frame.shape[1], height=frame.shape[0], stamp_ns=0)
    zenoh_settings = ZenohSettings(zenoh_listen=[f"tcp/127.0.0.1:{free_port()}"])
    with (
        RecognitionClient(transport=httpx.MockTransport(service), retries=0) as client,
        open_session(zenoh_settings) as session,
    ):
        for quality in (90, 20):
            settings = EdgeSettings(upload_jpeg_quality=quality, hires_timeout_s=0.1)
            node = EdgeNode(settings, StaticController(), client)
            node.camera.session = session  # as run() does: the camera asks on the edge's session
            event = node._recognize(frame, info, MissionSummary(0, "static"))
            assert event is not None and "422" in str(event.error)
    high, low = service.uploads
    assert high == fitted_upload(frame, LIMITS, "jpeg", 90)
    assert low == fitted_upload(frame, LIMITS, "jpeg", 20)
    assert len(low) < len(high) and _decoded(low).size == (640, 480)
