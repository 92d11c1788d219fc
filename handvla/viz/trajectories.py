"""Pictures of predicted hand trajectories: wrist and fingertip paths projected onto the image, and the
MANO hand meshes when a MANO model file is given.

Keypoints come from the integrated poses (`handvla.actions.trajectory.HandTrajectory`) through either
the MANO layer (when a MANO model file is given) or, without MANO, a `HandSkeleton` with the rest bone
lengths measured on the VITRA example (`handvla.hands.synthetic.synthetic_rest_skeleton`), so the
pictures need no licensed data. Everything is in the observation camera frame (x right, y down,
z forward), projected with the pinhole ``K`` of the official renderer (``f = W / (2 tan(fov_x / 2))``,
principal point at the centre).

With MANO, `render_samples` also draws the shaded hand meshes (`handvla.viz.mesh`, left and right in
their side colours): in the summary panels the mesh of the LAST pose (where the chunk ends) under the
full paths, in the video frames the mesh of the current pose (in place of the skeleton) under the paths
so far.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from handvla.actions.trajectory import HandTrajectory
from handvla.geometry import project
from handvla.hands import HandSkeleton
from handvla.hands.joints import MANO_PARENTS, MANO_TIP_PARENTS, OPENPOSE_PARENTS
from handvla.hands.joints import OPENPOSE_FINGERTIPS as FINGERTIPS
from handvla.hands.synthetic import synthetic_rest_skeleton
from handvla.viz.mesh import Mesh, draw_meshes

if TYPE_CHECKING:
    from handvla.hands import ManoLayer, ManoOutput

WRIST = 0
MIN_DEPTH = 0.05
SIDE_COLOURS = {"left": (255, 140, 0), "right": (0, 170, 255)}  # RGB
TIP_COLOURS = ((230, 60, 60), (60, 200, 60), (60, 90, 230), (220, 200, 40), (200, 60, 200))


def default_skeleton() -> HandSkeleton:
    """A skeleton with the VITRA example's measured bone lengths (no MANO file needed)."""
    rest, tips = synthetic_rest_skeleton()
    offsets = np.concatenate(
        [rest[1:] - rest[list(MANO_PARENTS[1:])], tips - rest[list(MANO_TIP_PARENTS)]], axis=0
    )
    return HandSkeleton(offsets=offsets, mean_pose=np.broadcast_to(np.eye(3), (15, 3, 3)).copy())


class KeypointModel:
    """21 OpenPose-order keypoints of posed hands, from MANO (``mano_path``) or `default_skeleton`;
    with MANO also the 778 mesh vertices."""

    def __init__(self, mano_path: str | Path | None = None):
        self.mano = None
        if mano_path is not None:
            from handvla.hands import load_mano_model

            self.mano = load_mano_model(mano_path)
        self.skeleton = default_skeleton()
        self._layers: dict[str, ManoLayer] = {}

    @property
    def source(self) -> str:
        return "mano" if self.mano is not None else "skeleton"

    def _layer(self, side: str) -> ManoLayer:
        import torch

        from handvla.hands import ManoLayer

        if side not in self._layers:
            self._layers[side] = ManoLayer(self.mano, side=side, dtype=torch.float64)
        return self._layers[side]

    def _posed_mano(self, traj: HandTrajectory, side: str, betas: np.ndarray | None) -> ManoOutput:
        import torch

        rot = torch.as_tensor(traj.rot.reshape(-1, 3, 3))
        b = None if betas is None else torch.as_tensor(np.broadcast_to(betas, (len(rot), 10)).copy())
        with torch.no_grad():
            return self._layer(side)(
                b,
                rot,
                torch.as_tensor(traj.hand_pose.reshape(-1, 15, 3, 3)),
                torch.as_tensor(traj.transl.reshape(-1, 3)),
            )

    def keypoints(self, traj: HandTrajectory, side: str, betas: np.ndarray | None = None) -> np.ndarray:
        """``(..., P, 21, 3)`` camera-frame keypoints of every pose of ``traj``."""
        lead = traj.transl.shape[:-1]
        if self.mano is None:
            out = self.skeleton.forward(
                traj.rot.reshape(-1, 3, 3),
                traj.hand_pose.reshape(-1, 15, 3, 3),
                traj.transl.reshape(-1, 3),
                side=side,
            )
        else:
            out = self._posed_mano(traj, side, betas).joints.numpy()
        return out.reshape(*lead, 21, 3)

    def vertices(self, traj: HandTrajectory, side: str, betas: np.ndarray | None = None) -> np.ndarray:
        """``(..., P, 778, 3)`` camera-frame MANO vertices of every pose of ``traj`` (needs MANO)."""
        if self.mano is None:
            raise ValueError("hand meshes need a MANO model file")
        out = self._posed_mano(traj, side, betas).vertices.numpy()
        return out.reshape(*traj.transl.shape[:-1], out.shape[-2], 3)

    def faces(self, side: str) -> np.ndarray:
        """``(1538, 3)`` triangles of ``side``'s mesh, wound outward (needs MANO)."""
        if self.mano is None:
            raise ValueError("hand meshes need a MANO model file")
        return self._layer(side).faces.numpy()


def _pixels(points: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    uv = project(points, K, min_depth=MIN_DEPTH)
    visible = (
        (points[..., 2] > MIN_DEPTH) & np.all(np.isfinite(uv), axis=-1) & np.all(np.abs(uv) < 1e5, axis=-1)
    )
    return uv, visible


def _polyline(canvas: np.ndarray, uv: np.ndarray, visible: np.ndarray, colour, thickness: int) -> None:
    n = len(uv)
    for a in range(n - 1):
        if visible[a] and visible[a + 1]:
            fade = 0.35 + 0.65 * (a + 1) / max(n - 1, 1)
            c = tuple(int(v * fade) for v in colour)
            p, q = (tuple(int(round(x)) for x in uv[a]), tuple(int(round(x)) for x in uv[a + 1]))
            cv2.line(canvas, p, q, c, thickness, cv2.LINE_AA)


def draw_paths(
    image: np.ndarray, keypoints: dict[str, np.ndarray], K: np.ndarray, upto: int | None = None
) -> np.ndarray:
    """Wrist (side colour, thick) and fingertip (one colour each) paths of poses ``0..upto``;
    ``keypoints[side]`` ``(P, 21, 3)``."""
    canvas = np.ascontiguousarray(image, dtype=np.uint8).copy()
    scale = max(1, round(min(canvas.shape[:2]) / 224))
    for side, points in keypoints.items():
        points = points if upto is None else points[: upto + 1]
        uv, visible = _pixels(points, K)
        for f, tip in enumerate(FINGERTIPS):
            _polyline(canvas, uv[:, tip], visible[:, tip], TIP_COLOURS[f], scale)
        _polyline(canvas, uv[:, WRIST], visible[:, WRIST], SIDE_COLOURS[side], 2 * scale)
        if visible[0, WRIST]:
            cv2.circle(canvas, tuple(int(round(x)) for x in uv[0, WRIST]), 3 * scale, SIDE_COLOURS[side], -1)
    return canvas


def draw_hand(image: np.ndarray, points: np.ndarray, K: np.ndarray, colour) -> np.ndarray:
    """The skeleton of one posed hand ``(21, 3)``."""
    canvas = np.ascontiguousarray(image, dtype=np.uint8).copy()
    uv, visible = _pixels(points, K)
    for j, p in enumerate(OPENPOSE_PARENTS):
        if p >= 0 and visible[j] and visible[p]:
            a, b = (tuple(int(round(x)) for x in uv[p]), tuple(int(round(x)) for x in uv[j]))
            cv2.line(canvas, a, b, colour, 1, cv2.LINE_AA)
    return canvas


def label(image: np.ndarray, text: str) -> np.ndarray:
    canvas = image.copy()
    cv2.putText(canvas, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(canvas, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return canvas


def grid(panels: Sequence[np.ndarray]) -> np.ndarray:
    """Tile equal-size panels in a ``ceil(sqrt(n))``-column grid (the official layout)."""
    n = len(panels)
    cols = math.ceil(math.sqrt(n))
    rows = math.ceil(n / cols)
    h, w = panels[0].shape[:2]
    out = np.zeros((rows * h, cols * w, 3), dtype=np.uint8)
    for i, panel in enumerate(panels):
        r, c = divmod(i, cols)
        out[r * h : (r + 1) * h, c * w : (c + 1) * w] = panel
    return out


def _meshes(vertices: dict[str, np.ndarray], faces: dict[str, np.ndarray], i: int, k: int) -> list[Mesh]:
    return [Mesh(v[i, k], faces[side], SIDE_COLOURS[side]) for side, v in vertices.items()]


def render_samples(
    image: np.ndarray,
    keypoints: dict[str, np.ndarray],
    K: np.ndarray,
    vertices: dict[str, np.ndarray] | None = None,
    faces: dict[str, np.ndarray] | None = None,
) -> tuple[np.ndarray, list[np.ndarray]]:
    """The summary picture (one panel per sample, full paths) and the video frames (pose k of every
    sample with its path so far, tiled the same way). ``keypoints[side]`` ``(S, P, 21, 3)``; with
    ``vertices[side]`` ``(S, P, V, 3)`` and ``faces[side]`` ``(F, 3)`` the hand meshes are drawn too
    (the last pose in the panels, pose k in frame k; module docstring)."""
    samples = next(iter(keypoints.values())).shape[0]
    poses = next(iter(keypoints.values())).shape[1]
    if (vertices is None) != (faces is None):
        raise ValueError("give both vertices and faces, or neither")
    panels = []
    for i in range(samples):
        canvas = image if vertices is None else draw_meshes(image, _meshes(vertices, faces, i, poses - 1), K)
        panels.append(label(draw_paths(canvas, {s: v[i] for s, v in keypoints.items()}, K), f"sample {i}"))
    frames = []
    for k in range(poses):
        tiles = []
        for i in range(samples):
            if vertices is None:
                canvas = draw_paths(image, {s: v[i] for s, v in keypoints.items()}, K, upto=k)
                for side, v in keypoints.items():
                    canvas = draw_hand(canvas, v[i, k], K, SIDE_COLOURS[side])
            else:
                canvas = draw_meshes(image, _meshes(vertices, faces, i, k), K)
                canvas = draw_paths(canvas, {s: v[i] for s, v in keypoints.items()}, K, upto=k)
            tiles.append(label(canvas, f"sample {i}  step {k}/{poses - 1}"))
        frames.append(grid(tiles))
    return grid(panels), frames
