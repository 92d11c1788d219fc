"""The audit report of processed videos: one HTML page per video, linked from ``report/index.html``.

Per video: the wrist speed of each hand with the cut points, the camera trajectory (top view and
per-frame rotation), and for each episode its 8 overlay frames (the main hand's future palm
trajectory drawn in), its instruction and rephrasings, "captions pending", or "N/A: dropped".
"""

from __future__ import annotations

import html
from pathlib import Path

import numpy as np

from handvla.episodes.dataset_dir import DatasetDir
from handvla.episodes.motion import camera_motion
from handvla.episodes.npy_io import read_episode
from handvla.episodes.records import CAPTION_NA, CAPTION_PENDING
from handvla.geometry import camera_centers
from handvla.json_io import read_json
from handvla.labeling.segment import Segment, SegmentConfig, wrist_speed

REPORT_DIR = "report"


def _plots(motion, segments: list[Segment], fps: float, out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.arange(motion.num_frames) / fps
    fig, axes = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    for ax, side in zip(axes, ("left", "right"), strict=True):
        hand = motion.hand(side)
        speed = np.where(hand.kept, wrist_speed(hand.transl_worldspace, fps, SegmentConfig().sigma_s), np.nan)
        ax.plot(t, speed, color="tab:blue")
        for s in segments:
            if s.side == side:
                ax.axvline(s.start / fps, color="tab:red", lw=0.8)
                ax.axvspan(s.start / fps, s.end / fps, color="tab:orange", alpha=0.08)
        ax.set(ylabel=f"{side} wrist m/s")
    axes[-1].set(xlabel="time (s)")
    fig.suptitle("wrist speed and cut points")
    fig.tight_layout()
    fig.savefig(out / "speed.png", dpi=100)
    plt.close(fig)
    centres = camera_centers(motion.extrinsics)
    steps = camera_motion(motion.extrinsics).rotation_steps_deg
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    axes[0].plot(centres[:, 0], centres[:, 2], marker=".")
    axes[0].set(title="camera path (x-z, m)", aspect="equal")
    axes[1].plot(t[1:], steps)
    axes[1].set(title="camera rotation per frame (deg)", xlabel="time (s)")
    fig.tight_layout()
    fig.savefig(out / "camera.png", dpi=100)
    plt.close(fig)
    return ["speed.png", "camera.png"]


def write_video_report(dataset: DatasetDir, video_name: str, video: Path, fps: float) -> Path:
    """Write ``report/{video}/index.html`` (with its images) from the video's stage results."""
    from handvla.labeling.caption.render import CaptionMotion, segment_images
    from handvla.video.reader import VideoReader

    work = dataset.root / "work" / video_name
    out = dataset.root / REPORT_DIR / video_name
    out.mkdir(parents=True, exist_ok=True)
    motion = read_episode(work / "motion.npy")
    segments = [Segment(**s) for s in read_json(work / "segments.json")]
    images = _plots(motion, segments, fps, out)
    caption_motion = CaptionMotion.from_episode(motion)
    blocks = []
    with VideoReader(video) as frames:
        for path in sorted(dataset.episodes_dir.glob(f"{dataset.name}_{video_name}_ep_*.npy")):
            episode = read_episode(path)
            start, end = int(episode.video_decode_frame[0]), int(episode.video_decode_frame[-1]) + 1
            shots = []
            for k, data in enumerate(
                segment_images(frames, caption_motion, episode.anno_type, start, end, max_side=320)
            ):
                name = f"{path.stem}_{k}.jpg"
                (out / name).write_bytes(data)
                shots.append(f"<img src='{name}' height='120'>")
            if episode.caption_status == CAPTION_PENDING:
                text = "<i>captions pending</i>"
            elif episode.caption_status == CAPTION_NA:
                text = "<i>N/A: dropped (no meaningful manipulation; no training samples)</i>"
            else:
                main = episode.text[episode.anno_type]
                rephrase = episode.text_rephrase[episode.anno_type]
                text = html.escape(main[0][0] if main else "")
                if rephrase:
                    text += (
                        "<ul>"
                        + "".join(f"<li>{html.escape(r.strip())}</li>" for r in rephrase[0][0])
                        + "</ul>"
                    )
            blocks.append(
                f"<h3>{html.escape(path.stem)}: {episode.anno_type} hand, frames {start}-{end - 1} "
                f"({episode.num_frames})</h3><p>{text}</p><p>{''.join(shots)}</p>"
            )
    page = (
        f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(video_name)}</title></head>"
        "<body>"
        f"<h1>{html.escape(video_name)}</h1><p>{motion.num_frames} frames, {len(segments)} segments, "
        f"{len(blocks)} episodes</p>"
        + "".join(f"<p><img src='{name}'></p>" for name in images)
        + "".join(blocks)
        + "</body></html>"
    )
    (out / "index.html").write_text(page)
    return out / "index.html"


def write_index(dataset: DatasetDir) -> Path:
    """``report/index.html`` linking every video page."""
    root = dataset.root / REPORT_DIR
    root.mkdir(exist_ok=True)
    pages = sorted(p.parent.name for p in root.glob("*/index.html"))
    items = "".join(f"<li><a href='{html.escape(n)}/index.html'>{html.escape(n)}</a></li>" for n in pages)
    (root / "index.html").write_text(
        f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(dataset.name)}</title></head>"
        f"<body><h1>{html.escape(dataset.name)}: {len(pages)} videos</h1><ul>{items}</ul></body></html>"
    )
    return root / "index.html"
