"""The choices of a LeRobot export (camera storage, video codec), importable without its heavy modules."""

from __future__ import annotations

from dataclasses import dataclass

CAMERA_MODES: dict[str, dict[str, str]] = {
    # Evetac frames are single-pixel events on grey: a lossy codec smears them (SVT-AV1 at CRF 30:
    # mean error 1.8 levels, up to 129 at an event), so by default they stay lossless PNG.
    "video": {
        "observation.images.gelsight": "video",
        "observation.images.evetac": "image",
        "observation.images.realsense": "video",
    },
    "all-video": {
        "observation.images.gelsight": "video",
        "observation.images.evetac": "video",
        "observation.images.realsense": "video",
    },
    "image": {
        "observation.images.gelsight": "image",
        "observation.images.evetac": "image",
        "observation.images.realsense": "image",
    },
}
"""``--cameras`` choices: per camera feature, ``video`` (MP4 under ``videos/``) or ``image`` (PNG in the parquet)."""


@dataclass(frozen=True)
class VideoCodec:
    """An encoder and its settings: FFmpeg encoder name, the codec name LeRobot records, options."""

    encoder: str
    codec_name: str
    options: dict
    pix_fmt: str = "yuv420p"


VIDEO_CODECS: dict[str, VideoCodec] = {
    # LeRobot's defaults: SVT-AV1, CRF 30, a key frame every 2 frames (fast random access).
    "av1": VideoCodec("libsvtav1", "av1", {"crf": "30", "g": "2"}),
    "h264": VideoCodec("libx264", "h264", {"crf": "23", "g": "2"}),
}
"""``--vcodec`` choices."""
