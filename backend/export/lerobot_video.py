"""Camera features of a LeRobot export as video: one MP4 per camera and file index, episodes back to back.

As LeRobot v3.0 stores them: ``videos/<key>/chunk-CCC/file-FFF.mp4``, frame ``j`` of an episode at
presentation time ``from_timestamp + j / fps`` of its file, a new file once one passes
``video_files_size_in_mb``. Encoded through PyAV (its wheel bundles FFmpeg with SVT-AV1 and x264).
"""

from __future__ import annotations

import contextlib
import fractions
import os
from pathlib import Path
from typing import Iterator

import av
import numpy as np

from tactilab.backend.export.lerobot_options import VideoCodec

VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"


@contextlib.contextmanager
def caller_scheduling_kept() -> Iterator[None]:
    """Give the calling thread its scheduling policy back after the block.

    SVT-AV1 switches the thread that opens an encoder to SCHED_FIFO priority 99 when it may (as root,
    measured with PyAV's bundled build): that thread, and every process it starts later (a browser, a
    training job), would then starve whatever else runs on the cores.
    """
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        yield
    finally:
        if (os.sched_getscheduler(0), os.sched_getparam(0)) != (policy, param):
            os.sched_setscheduler(0, policy, param)


class VideoTrack:
    """The MP4 files of one camera feature; :meth:`add_episode` per episode, :meth:`close` at the end."""

    def __init__(
        self, root: Path, key: str, fps: int, codec: VideoCodec, size: tuple[int, int], chunks_size: int, file_limit_mb: float
    ):
        self.root, self.key, self.fps, self.codec = Path(root), key, int(fps), codec
        self.width, self.height = size
        self.chunks_size, self.limit_bytes = chunks_size, float(file_limit_mb) * 1024 * 1024
        self.chunk_index = self.file_index = 0
        self._container = None
        self._stream = None
        self._frames_in_file = 0
        self._bytes_in_file = 0
        self.files: list[str] = []

    def add_episode(self, frames: np.ndarray) -> dict:
        """Encode (N, H, W, 3) uint8 RGB frames; returns the episode's ``videos/<key>/…`` columns."""
        if self._container is not None and self._bytes_in_file >= self.limit_bytes:
            self._close_file()
            self.file_index += 1
            if self.file_index == self.chunks_size:
                self.chunk_index, self.file_index = self.chunk_index + 1, 0
        if self._container is None:
            self._open_file()
        start = self._frames_in_file
        with caller_scheduling_kept():  # the encoder opens at its first frame
            for frame in frames:
                video_frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
                video_frame.pts = self._frames_in_file
                self._mux(self._stream.encode(video_frame))
                self._frames_in_file += 1
        prefix = f"videos/{self.key}"
        return {
            f"{prefix}/chunk_index": self.chunk_index,
            f"{prefix}/file_index": self.file_index,
            f"{prefix}/from_timestamp": start / self.fps,
            f"{prefix}/to_timestamp": self._frames_in_file / self.fps,
        }

    def close(self) -> None:
        """Flush the encoder and close the open file."""
        if self._container is not None:
            self._close_file()

    def _open_file(self) -> None:
        rel = VIDEO_PATH.format(video_key=self.key, chunk_index=self.chunk_index, file_index=self.file_index)
        (self.root / rel).parent.mkdir(parents=True, exist_ok=True)
        os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole configuration to stderr otherwise
        self._container = av.open(str(self.root / rel), "w")
        stream = self._container.add_stream(self.codec.encoder, rate=self.fps)
        stream.width, stream.height, stream.pix_fmt = self.width, self.height, self.codec.pix_fmt
        stream.time_base = fractions.Fraction(1, self.fps)
        stream.options = dict(self.codec.options)
        self._stream = stream
        self._frames_in_file = self._bytes_in_file = 0
        self.files.append(rel)

    def _mux(self, packets) -> None:
        for packet in packets:
            self._bytes_in_file += packet.size
            self._container.mux(packet)

    def _close_file(self) -> None:
        with caller_scheduling_kept():
            self._mux(self._stream.encode())
            self._container.close()
        self._container = self._stream = None


def video_info(height: int, width: int, fps: int, codec: VideoCodec) -> dict:
    """The ``info`` block of a video feature in ``meta/info.json`` (LeRobot's keys)."""
    return {
        "video.height": int(height),
        "video.width": int(width),
        "video.codec": codec.codec_name,
        "video.pix_fmt": codec.pix_fmt,
        "video.is_depth_map": False,
        "video.fps": int(fps),
        "video.channels": 3,
        "has_audio": False,
    }
