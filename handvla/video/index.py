"""The frame index of a video stream, built by demuxing packets (no decoding).

A frame's index is its 0-based position in the sequence of decoded frames in presentation order, as
decord and the official VITRA loader count them (``video_decode_frame[f]``). It is found from the
packets' presentation timestamps (pts): sorted ascending, the ``i``-th pts is frame ``i``. Nothing is
derived from ``time * fps``, so variable frame rate is handled. Keyframes are recorded as frame
indices with their pts and dts (seeks aim at the pts; a demuxer that seeks by dts may overshoot it,
and is then asked for the dts).

Streams whose packets carry no pts (e.g. a raw ``.h264`` elementary stream) or carry duplicates get a
*counting* index: ``num_frames`` = the number of packets, no pts, and one "keyframe" at 0 (every
access decodes forward from the start, counting frames in output order).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from fractions import Fraction

import numpy as np

from handvla.video.errors import VideoError


@dataclass(frozen=True)
class PacketInfo:
    """What the index needs from one demuxed packet (timestamps in stream ``time_base`` units)."""

    pts: int | None
    dts: int | None
    is_keyframe: bool
    duration: int = 0
    is_discard: bool = False


@dataclass(frozen=True, eq=False)
class StreamIndex:
    """Frame index ↔ timestamp map and keyframe positions of one video stream.

    * ``pts`` ``(N,)`` int64, ascending: presentation timestamp of frame ``i`` (stream ``time_base``
      units); ``None`` for a counting index.
    * ``keyframes`` ``(K,)`` int64, ascending frame indices of keyframes (always starts with 0).
    * ``keyframe_dts`` ``(K,)`` int64: decode timestamp of each keyframe (its pts when the packet
      has no dts); a seek aimed at the keyframe's pts that overshoots is retried at this one.
    * ``end_pts``: the largest ``pts + duration`` over packets (end of the last frame), or ``None``.
    * ``declared_frames``: the frame count the container header states (0 when it states none).
    """

    num_frames: int
    pts: np.ndarray | None
    keyframes: np.ndarray
    keyframe_dts: np.ndarray
    time_base: Fraction | None
    end_pts: int | None = None
    declared_frames: int = 0
    _pts_to_index: dict[int, int] = field(default_factory=dict, repr=False)

    @property
    def seekable(self) -> bool:
        """Whether frames can be located by pts (False for a counting index)."""
        return self.pts is not None

    def index_of_pts(self, pts: int | None) -> int | None:
        """Frame index of a decoded frame's pts, or ``None`` when it is not a frame of the index."""
        if pts is None:
            return None
        return self._pts_to_index.get(int(pts))

    def keyframe_position(self, frame: int) -> int:
        """Position in ``keyframes`` of the last keyframe at or before frame ``frame``."""
        return max(int(np.searchsorted(self.keyframes, frame, side="right")) - 1, 0)

    def keyframe_at_or_before(self, frame: int) -> int:
        """Frame index of the last keyframe at or before frame ``frame``."""
        return int(self.keyframes[self.keyframe_position(frame)])

    def timestamps(self, fps: float | None = None) -> np.ndarray:
        """Presentation time of every frame in seconds ``(N,)`` float64.

        For a counting index (no pts) this is ``arange(N) / fps`` and needs ``fps``.
        """
        if self.pts is not None and self.time_base is not None:
            return self.pts.astype(np.float64) * float(self.time_base)
        if not fps:
            raise ValueError("a counting frame index has no timestamps; pass fps")
        return np.arange(self.num_frames, dtype=np.float64) / fps


def index_from_packets(
    packets: Iterable[PacketInfo],
    time_base: Fraction | None,
    declared_frames: int = 0,
    path: str = "<video>",
) -> StreamIndex:
    """Build a `StreamIndex` from the packets of one stream in demux (decode) order.

    Packets flagged ``is_discard`` (dropped by the decoder, e.g. cut by an edit list) are left out.
    Raises `VideoError` naming ``path`` when the stream has no packets or has fewer packets than the
    header declares (a truncated file).
    """
    kept = []
    n_total = 0
    for packet in packets:
        n_total += 1
        if not packet.is_discard:
            kept.append(packet)
    if declared_frames > 0 and n_total < declared_frames:
        raise VideoError(
            path,
            f"truncated file: the header declares {declared_frames} frames but only {n_total} are present",
        )
    if not kept:
        raise VideoError(path, "the video stream has no frames")
    pts_list = [p.pts for p in kept]
    if any(p is None for p in pts_list) or len(set(pts_list)) != len(pts_list):
        empty = np.zeros(1, dtype=np.int64)
        return StreamIndex(
            num_frames=len(kept),
            pts=None,
            keyframes=empty,
            keyframe_dts=empty.copy(),
            time_base=time_base,
            declared_frames=declared_frames,
        )
    pts = np.sort(np.asarray(pts_list, dtype=np.int64))
    pts_to_index = {int(p): i for i, p in enumerate(pts)}
    key_pairs = sorted(
        (pts_to_index[int(p.pts)], int(p.dts) if p.dts is not None else int(p.pts))
        for p in kept
        if p.is_keyframe
    )
    if not key_pairs or key_pairs[0][0] != 0:
        # The first frame is where decoding starts from the beginning; treat it as a keyframe
        # (a seek to the first timestamp lands on the first packet).
        first = kept[0]
        key_pairs.insert(0, (0, int(first.dts) if first.dts is not None else int(pts[0])))
    end_pts = max(int(p.pts) + int(p.duration or 0) for p in kept)
    return StreamIndex(
        num_frames=len(kept),
        pts=pts,
        keyframes=np.asarray([k for k, _ in key_pairs], dtype=np.int64),
        keyframe_dts=np.asarray([t for _, t in key_pairs], dtype=np.int64),
        time_base=time_base,
        end_pts=end_pts,
        declared_frames=declared_frames,
        _pts_to_index=pts_to_index,
    )
