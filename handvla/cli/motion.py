"""``handvla motion VIDEO --out FILE.npy``: 3D motion labels of a video as one VITRA-1M episode."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(add_completion=False, help=__doc__)


@app.command()
def motion(
    video: Annotated[Path, typer.Argument(help="input video")],
    out: Annotated[Path, typer.Option("--out", help="episode file to write (.npy)")],
    intrinsics: Annotated[
        Path | None, typer.Option("--intrinsics", help="K (3x3) or Ego4D {K, D, xi} file")
    ] = None,
    fov_deg: Annotated[
        float | None, typer.Option("--fov-deg", help="horizontal field of view, degrees")
    ] = None,
    motion_threshold: Annotated[
        float | None, typer.Option(help="moving-camera flow threshold (fraction of the width per frame)")
    ] = None,
) -> None:
    """Label VIDEO (camera, intrinsics, both hands) and write the episode to OUT."""
    from handvla.episodes import write_episode
    from handvla.labeling import MotionOptions, label_motion
    from handvla.perception.intrinsics import IntrinsicsError
    from handvla.perception.mediapipe_hands import HandModelError
    from handvla.video import VideoError

    if not video.is_file():
        typer.echo(f"error: {video}: no such video file", err=True)
        raise typer.Exit(2)
    options = MotionOptions(intrinsics=intrinsics, fov_deg=fov_deg, motion_threshold=motion_threshold)
    try:
        result = label_motion(video, options)
    except (VideoError, ValueError) as err:
        msg = str(err) if str(video) in str(err) else f"{video}: {err}"
        typer.echo(f"error: cannot label {msg}", err=True)
        raise typer.Exit(2) from None
    except (HandModelError, IntrinsicsError) as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(2) from None
    write_episode(out, result.episode)
    ep = result.episode
    m = result.motion
    typer.echo(
        f"{video.name}: {ep.num_frames} frames, camera {'moving' if m.moving else 'static'} "
        f"(score {m.score:.4f}, threshold {m.threshold:.4f}), K from {result.intrinsics_source} "
        f"(fx {ep.intrinsics[0, 0]:.1f}), right kept {int(ep.kept('right').sum())}, "
        f"left kept {int(ep.kept('left').sum())}, path {ep.total_transl_dist:.3f} m"
    )
    for note in result.notes:
        typer.echo(f"note: {note}")
    typer.echo(f"wrote {out}")
