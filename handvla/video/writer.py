"""A small video encoder: RGB uint8 frames → a video file (PyAV; libx264, mpeg4, libvpx-vp9, ...).

Used by the tests to generate videos with chosen GOP structure, timestamps and rotation, and by
visualisation. The frame size is taken from the first frame.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from fractions import Fraction
from pathlib import Path
from types import TracebackType
from typing import Any

import av
import numpy as np

from handvla.video.errors import VideoError


class VideoWriter:
    """Encode RGB uint8 ``(H, W, 3)`` frames into ``path`` (a context manager).

    Parameters:
        fps: nominal frame rate (frames/s); frames get pts ``0, 1, 2, ...`` in units of ``1/fps``
            unless ``write`` is given a pts.
        codec: FFmpeg encoder name (``"libx264"``, ``"mpeg4"``, ``"libvpx-vp9"``, ...).
        gop_size: keyframe interval in frames (1 = every frame a keyframe; larger than the video =
            a single keyframe); ``None`` keeps the encoder default. For libx264 scene-cut keyframes
            are disabled when it is set, so keyframes fall exactly every ``gop_size`` frames.
        bframes: maximum consecutive B-frames (``None``: encoder default; 0: none).
        open_gop: libx264 open GOPs (keyframes that are not IDR; leading B-frames refer back).
        crf: libx264 / vp9 constant rate factor (quality; lower is better), ``None`` = default.
        pix_fmt: encoder pixel format; default ``yuv420p``, or ``yuv444p`` when a side is odd.
        time_base: time base of the pts passed to `write` (default ``1/fps``).
        rotation: display-matrix rotation in degrees counter-clockwise to store (metadata only).
        faststart: put the mp4 index (moov) before the data.
        options: extra encoder options (strings).
    """

    def __init__(
        self,
        path: str | Path,
        fps: float = 30.0,
        *,
        codec: str = "libx264",
        gop_size: int | None = None,
        bframes: int | None = None,
        open_gop: bool = False,
        crf: int | None = None,
        pix_fmt: str | None = None,
        time_base: Fraction | None = None,
        rotation: int | None = None,
        faststart: bool = False,
        options: dict[str, str] | None = None,
    ):
        self.path = Path(path)
        self.fps = Fraction(fps).limit_denominator(1001000)
        self.codec = codec
        self.gop_size = gop_size
        self.bframes = bframes
        self.open_gop = open_gop
        self.crf = crf
        self.pix_fmt = pix_fmt
        self.time_base = time_base if time_base is not None else 1 / self.fps
        self.rotation = rotation
        self.options = dict(options or {})
        container_options = {"movflags": "+faststart"} if faststart else {}
        if not self.path.parent.is_dir():
            raise VideoError(self.path, "cannot be created for writing (its folder does not exist)")
        try:
            self._container: Any = av.open(str(self.path), mode="w", options=container_options)
        except (av.FFmpegError, OSError) as err:
            raise VideoError(self.path, f"cannot be created for writing ({err})") from None
        self._stream: Any = None
        self._count = 0
        self._last_pts: int | None = None

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    @property
    def frames_written(self) -> int:
        """How many frames were passed to `write`."""
        return self._count

    def _encoder_options(self) -> dict[str, str]:
        opts: dict[str, str] = {}
        if self.codec == "libx264":
            params = []
            if self.gop_size is not None:
                params += [f"keyint={self.gop_size}", f"min-keyint={self.gop_size}", "scenecut=0"]
            if self.bframes is not None:
                params.append(f"bframes={self.bframes}")
            if self.open_gop:
                params.append("open-gop=1")
            if params:
                opts["x264-params"] = ":".join(params)
        if self.crf is not None:
            opts["crf"] = str(self.crf)
        opts.update(self.options)
        return opts

    def _open_stream(self, height: int, width: int) -> None:
        pix_fmt = self.pix_fmt or ("yuv420p" if height % 2 == 0 and width % 2 == 0 else "yuv444p")
        try:
            stream = self._container.add_stream(self.codec, rate=self.fps, options=self._encoder_options())
        except (av.FFmpegError, ValueError) as err:
            raise VideoError(self.path, f"encoder {self.codec!r} is unavailable ({err})") from None
        stream.width, stream.height, stream.pix_fmt = width, height, pix_fmt
        stream.codec_context.time_base = self.time_base
        if self.gop_size is not None:
            stream.codec_context.gop_size = self.gop_size
        if self.bframes is not None and self.codec != "libx264":
            stream.codec_context.max_b_frames = self.bframes
        if self.rotation:
            stream.set_display_rotation(self.rotation)
        self._stream = stream

    def write(self, frame: np.ndarray, pts: int | None = None) -> None:
        """Encode one RGB uint8 ``(H, W, 3)`` frame; ``pts`` in ``time_base`` units (default: count)."""
        frame = np.ascontiguousarray(frame)
        if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
            raise ValueError(f"frames must be uint8 (H, W, 3), got {frame.dtype} {frame.shape}")
        if self._stream is None:
            self._open_stream(frame.shape[0], frame.shape[1])
        elif (frame.shape[0], frame.shape[1]) != (self._stream.height, self._stream.width):
            raise ValueError(
                f"frame {self._count} is {frame.shape[:2]}, the video is "
                f"{(self._stream.height, self._stream.width)}"
            )
        if pts is None:
            pts = round(self._count / (self.fps * self.time_base))
        if self._last_pts is not None and pts <= self._last_pts:
            raise ValueError(f"pts must increase: {pts} after {self._last_pts}")
        vf = av.VideoFrame.from_ndarray(frame, format="rgb24")
        vf.pts = int(pts)
        vf.time_base = self.time_base
        try:
            for packet in self._stream.encode(vf):
                self._container.mux(packet)
        except av.FFmpegError as err:
            raise VideoError(self.path, f"encoding frame {self._count} failed ({err})") from None
        self._last_pts = int(pts)
        self._count += 1

    def close(self) -> None:
        """Flush the encoder and finish the file (idempotent)."""
        if self._container is None:
            return
        try:
            if self._stream is not None:
                for packet in self._stream.encode():
                    self._container.mux(packet)
        except av.FFmpegError as err:
            raise VideoError(self.path, f"flushing the encoder failed ({err})") from None
        finally:
            self._container.close()
            self._container = None


def write_video(
    path: str | Path,
    frames: Iterable[np.ndarray],
    fps: float = 30.0,
    *,
    pts: Sequence[int] | None = None,
    **kwargs: Any,
) -> Path:
    """Encode RGB uint8 ``(H, W, 3)`` frames into ``path``; returns the path.

    ``pts`` (one per frame, increasing, in ``time_base`` units) gives irregular timestamps (variable
    frame rate); ``kwargs`` go to `VideoWriter`.
    """
    with VideoWriter(path, fps, **kwargs) as writer:
        for k, frame in enumerate(frames):
            writer.write(frame, None if pts is None else int(pts[k]))
    return Path(path)
