"""Hand-and-forearm masks from 2D landmarks (to keep hands out of flow and SfM).

A mask is the convex hull of the 21 landmarks plus a forearm strip running from the wrist, away from
the middle-finger base, to the image border, dilated by ``margin`` (default: 25 px at 480 px width,
scaled with the width). Frames without a detection take the nearest detected frame's mask (within
``reach`` frames) dilated 1.5 times more; other frames are empty.
"""

from __future__ import annotations

import cv2
import numpy as np

from handvla.perception.protocols import HandDetections


def hand_mask(
    keypoints_2d: list[np.ndarray], image_size: tuple[int, int], margin: int | None = None
) -> np.ndarray:
    """``(H, W)`` uint8 mask (255 = hand) of the hands with landmarks ``keypoints_2d`` (each (21, 2))."""
    h, w = image_size
    margin = int(round(25 * w / 480)) if margin is None else int(margin)
    mask = np.zeros((h, w), dtype=np.uint8)
    diag = float(np.hypot(h, w))
    for pts in keypoints_2d:
        pts = np.asarray(pts, dtype=np.float64)
        cv2.fillConvexPoly(mask, cv2.convexHull(np.round(pts).astype(np.int32)), 255)
        wrist, mcp = pts[0], pts[9]
        direction = wrist - mcp
        norm = np.linalg.norm(direction)
        if norm > 1e-6:
            end = wrist + direction / norm * diag
            width = max(int(round(0.8 * np.linalg.norm(pts[5] - pts[17]))), 4)
            cv2.line(mask, tuple(np.round(wrist).astype(int)), tuple(np.round(end).astype(int)), 255, width)
    if margin > 0:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * margin + 1, 2 * margin + 1))
        mask = cv2.dilate(mask, kernel)
    return mask


def detection_masks(
    detections: HandDetections, reach: int = 5, margin: int | None = None
) -> list[np.ndarray]:
    """One mask per frame (see the module docstring)."""
    h, w = detections.image_size
    margin = int(round(25 * w / 480)) if margin is None else int(margin)
    masks: list[np.ndarray | None] = []
    for frame in detections.frames:
        masks.append(hand_mask([o.keypoints_2d for o in frame.values()], (h, w), margin) if frame else None)
    have = np.array([m is not None for m in masks])
    out = []
    extra = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (margin + 1, margin + 1))
    for t, m in enumerate(masks):
        if m is not None:
            out.append(m)
            continue
        near = np.flatnonzero(have)
        near = near[np.abs(near - t) <= reach]
        if near.size:
            src = masks[int(near[np.argmin(np.abs(near - t))])]
            out.append(cv2.dilate(src, extra))
        else:
            out.append(np.zeros((h, w), dtype=np.uint8))
    return out
