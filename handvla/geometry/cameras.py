"""Camera models: pinhole intrinsics, FoV <-> focal, resize / crop, projection, and the unified
(Mei) omnidirectional model with an undistortion map to pinhole.

Conventions: OpenCV camera frame (x right, y down, z forward); intrinsics ``K`` are ``(3, 3)`` in
pixels; FoVs are full angles in radians; image sizes are ``(height, width)`` where a pair is given.
The official VITRA code assumes the principal point is the image centre, so an image described only
by ``K`` has width ``2 cx`` and height ``2 cy`` (`fov_from_intrinsics`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """Pinhole ``K`` ``(3, 3)`` from focal lengths and principal point (pixels)."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def focal_from_fov(fov: np.ndarray | float, size: np.ndarray | float) -> np.ndarray:
    """Focal length in pixels for a full FoV (radians) across ``size`` pixels."""
    return np.asarray(size, dtype=np.float64) / (2.0 * np.tan(np.asarray(fov, dtype=np.float64) / 2.0))


def fov_from_focal(focal: np.ndarray | float, size: np.ndarray | float) -> np.ndarray:
    """Full FoV in radians of ``size`` pixels seen with a focal length of ``focal`` pixels."""
    return 2.0 * np.arctan(np.asarray(size, dtype=np.float64) / (2.0 * np.asarray(focal, dtype=np.float64)))


def fov_from_intrinsics(K: np.ndarray, image_size: tuple[int, int] | None = None) -> np.ndarray:
    """``(fov_x, fov_y)`` in radians, shape ``(2,)``.

    Without ``image_size`` the image is ``2 cx`` wide and ``2 cy`` high (the official
    ``calculate_fov``); with ``image_size = (height, width)`` those are used instead.
    """
    K = np.asarray(K, dtype=np.float64)
    if image_size is None:
        height, width = 2.0 * K[1, 2], 2.0 * K[0, 2]
    else:
        height, width = image_size
    return np.array([fov_from_focal(K[0, 0], width), fov_from_focal(K[1, 1], height)])


def intrinsics_from_fov(fov_x: float, image_size: tuple[int, int], fov_y: float | None = None) -> np.ndarray:
    """``K`` for an image of ``(height, width)`` with principal point at the centre.

    ``fov_y`` defaults to square pixels (``fy = fx``).
    """
    height, width = image_size
    fx = float(focal_from_fov(fov_x, width))
    fy = fx if fov_y is None else float(focal_from_fov(fov_y, height))
    return intrinsics_matrix(fx, fy, width / 2.0, height / 2.0)


def scale_intrinsics(K: np.ndarray, scale_x: float, scale_y: float) -> np.ndarray:
    """``K`` after resizing the image by ``(scale_x, scale_y)`` (pixel-edge convention)."""
    K = np.array(K, dtype=np.float64)
    K[0, :] *= scale_x
    K[1, :] *= scale_y
    K[2, :] = (0.0, 0.0, 1.0)
    return K


def resize_intrinsics(K: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """``K`` of a ``2cx x 2cy`` image resized to ``(height, width)`` (the official
    ``compute_new_intrinsics_resize``: ``scale_x = W / 2cx``, ``scale_y = H / 2cy``)."""
    K = np.asarray(K, dtype=np.float64)
    height, width = image_size
    return scale_intrinsics(K, width / (2.0 * K[0, 2]), height / (2.0 * K[1, 2]))


def crop_intrinsics(K: np.ndarray, x0: float, y0: float) -> np.ndarray:
    """``K`` of the crop whose top-left corner is pixel ``(x0, y0)`` of the source image."""
    K = np.array(K, dtype=np.float64)
    K[0, 2] -= x0
    K[1, 2] -= y0
    return K


def center_crop_intrinsics(
    K: np.ndarray, source_size: float, crop_size: float, target_size: float
) -> np.ndarray:
    """``K`` after a centred square crop of ``crop_size`` px from a square ``source_size`` px image,
    resized to ``target_size`` px (the official ``compute_new_intrinsics_crop`` for EgoExo4D)."""
    offset = (source_size - crop_size) / 2.0
    cropped = crop_intrinsics(K, offset, offset)
    s = target_size / crop_size
    return scale_intrinsics(cropped, s, s)


def project(points: np.ndarray, K: np.ndarray, min_depth: float | None = None) -> np.ndarray:
    """Pinhole projection of camera-frame points ``(..., 3)`` -> pixels ``(..., 2)``.

    ``min_depth`` clips z from below before dividing (the official trajectory projection uses 0.05).
    """
    points = np.asarray(points, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    z = points[..., 2:3] if min_depth is None else np.maximum(points[..., 2:3], min_depth)
    uvw = np.einsum("ij,...j->...i", K, np.concatenate([points[..., :2] / z, np.ones_like(z)], axis=-1))
    return uvw[..., :2]


def unproject(pixels: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels ``(..., 2)`` with depths ``(...)`` (z, metres) -> camera-frame points ``(..., 3)``."""
    pixels = np.asarray(pixels, dtype=np.float64)
    ones = np.ones((*pixels.shape[:-1], 1))
    rays = np.einsum(
        "ij,...j->...i",
        np.linalg.inv(np.asarray(K, dtype=np.float64)),
        np.concatenate([pixels, ones], -1),
    )
    return rays * np.asarray(depth, dtype=np.float64)[..., None]


@dataclass(frozen=True)
class UnifiedCamera:
    """The unified (Mei) omnidirectional camera, as ``cv2.omnidir`` and Ego4D's intrinsics files.

    A point is put on the unit sphere, shifted by ``xi`` along z, projected to normalised
    coordinates, distorted radially (``k1, k2``) and tangentially (``p1, p2``), then mapped by ``K``
    (which may carry a skew ``K[0, 1]``). ``xi = 0`` with zero distortion is a pinhole camera.
    """

    K: np.ndarray  # (3, 3) pixels
    D: np.ndarray  # (4,) k1, k2, p1, p2
    xi: float

    def _distort(self, m: np.ndarray) -> np.ndarray:
        k1, k2, p1, p2 = np.asarray(self.D, dtype=np.float64).reshape(4)
        x, y = m[..., 0], m[..., 1]
        r2 = x * x + y * y
        radial = 1.0 + k1 * r2 + k2 * r2 * r2
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        return np.stack([xd, yd], axis=-1)

    def project(self, points: np.ndarray) -> np.ndarray:
        """Camera-frame points ``(..., 3)`` -> distorted pixels ``(..., 2)``."""
        points = np.asarray(points, dtype=np.float64)
        s = points / np.linalg.norm(points, axis=-1, keepdims=True)
        denom = s[..., 2:3] + self.xi
        md = self._distort(s[..., :2] / denom)
        K = np.asarray(self.K, dtype=np.float64)
        u = K[0, 0] * md[..., 0] + K[0, 1] * md[..., 1] + K[0, 2]
        v = K[1, 1] * md[..., 1] + K[1, 2]
        return np.stack([u, v], axis=-1)

    def unproject(self, pixels: np.ndarray, iterations: int = 20) -> np.ndarray:
        """Distorted pixels ``(..., 2)`` -> unit rays ``(..., 3)`` (distortion inverted by fixed-point
        iteration, accurate for the moderate distortions of real lenses)."""
        pixels = np.asarray(pixels, dtype=np.float64)
        K = np.asarray(self.K, dtype=np.float64)
        yd = (pixels[..., 1] - K[1, 2]) / K[1, 1]
        xd = (pixels[..., 0] - K[0, 2] - K[0, 1] * yd) / K[0, 0]
        md = np.stack([xd, yd], axis=-1)
        m = md.copy()
        for _ in range(iterations):
            m = m - (self._distort(m) - md)
        r2 = np.sum(m * m, axis=-1, keepdims=True)
        factor = (self.xi + np.sqrt(1.0 + (1.0 - self.xi**2) * r2)) / (r2 + 1.0)
        rays = np.concatenate([factor * m, factor - self.xi], axis=-1)
        return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def undistort_map(
    camera: UnifiedCamera, K_new: np.ndarray, image_size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Maps for ``cv2.remap`` that render a pinhole image with intrinsics ``K_new`` and size
    ``(height, width)`` from an image of ``camera``: ``(map_x, map_y)``, each ``(height, width)``
    float32, giving for every target pixel the source pixel to sample."""
    height, width = image_size
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    rays = unproject(np.stack([u, v], axis=-1), np.ones((height, width)), K_new)
    src = camera.project(rays)
    return src[..., 0].astype(np.float32), src[..., 1].astype(np.float32)
