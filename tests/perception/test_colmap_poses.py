"""KLT tracks, keyframes, PnP, triangulation and the KLT + COLMAP + PnP camera poses on generated scenes."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from handvla.geometry import geodesic_angle, intrinsics_matrix, invert_se3
from handvla.perception.colmap_poses import ColmapPoses, SfMError, verified_pairs
from handvla.perception.klt_tracks import FeatureTracks, select_keyframes, track_features
from handvla.perception.native_logs import VERBOSE_ENV
from handvla.perception.track_registration import (
    MAX_ROTATION_STD_DEG,
    register_frame,
    rotation_std_deg,
    triangulate_tracks,
)

H, W = 240, 320
K = intrinsics_matrix(200.0, 200.0, W / 2, H / 2)
# Planes n·X = d in world coordinates: a back wall, floor, ceiling and two side faces (with 3 planes and
# the slow motion below, the focal is not observable: even COLMAP's SIFT pipeline found 1200 px)
PLANES = [
    (np.array([0.0, 0.0, 1.0]), 4.0),
    (np.array([0.0, 1.0, 0.0]), 0.8),
    (np.array([1.0, 0.0, 0.4]), 1.3),
    (np.array([-1.0, 0.0, 0.5]), 1.2),
    (np.array([0.0, -1.0, 0.3]), 0.9),
]


def _texture(seed: int, size: int = 512) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (size, size)).astype(np.float32), (0, 0), 2)
    return np.clip((img - img.mean()) * 5 + 128, 0, 255).astype(np.uint8)


def _render(c2w: np.ndarray, textures: list[np.ndarray]) -> np.ndarray:
    """Each pixel shows the nearest plane, textured by its (wrapped) in-plane coordinates."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ c2w[:3, :3].T
    centre = c2w[:3, 3]
    best, out = np.full((H, W), np.inf), np.zeros((H, W), np.uint8)
    for (n, d), tex in zip(PLANES, textures, strict=True):
        n, d = n / np.linalg.norm(n), d / np.linalg.norm(n)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (d - centre @ n) / (rays @ n)
        s = np.where(np.isfinite(s) & (s > 0), s, np.inf)
        pts = centre + rays * np.where(np.isfinite(s), s, 0.0)[..., None]
        a = np.cross(n, [0.3, 0.5, 0.8])
        a /= np.linalg.norm(a)
        b = np.cross(n, a)
        tu = (pts @ a * 120).astype(np.float32) % tex.shape[1]
        tv = (pts @ b * 120).astype(np.float32) % tex.shape[0]
        img = cv2.remap(tex, tu, tv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        closer = s < best
        out[closer], best[closer] = img[closer], s[closer]
    return np.repeat(out[..., None], 3, axis=2)


def _scene(
    rotation: list[float], translation: list[float], n: int = 16
) -> tuple[list[np.ndarray], np.ndarray]:
    """Frames and world→camera poses of a camera rotating and moving at constant speed."""
    textures = [_texture(k) for k in range(len(PLANES))]
    c2w = np.tile(np.eye(4), (n, 1, 1))
    for t in range(n):
        c2w[t, :3, :3] = cv2.Rodrigues(np.array(rotation) * t)[0]
        c2w[t, :3, 3] = np.array(translation) * t
    return [_render(c2w[t], textures) for t in range(n)], invert_se3(c2w)


@pytest.fixture(scope="module")
def slow_scene():
    return _scene([0.004, 0.012, 0.002], [0.025, -0.004, 0.01])


@pytest.fixture(scope="module")
def fast_scene():
    return _scene([0.01, 0.03, 0.0], [0.04, 0.01, 0.02])


def _rel(R: np.ndarray) -> np.ndarray:
    return R[1:] @ np.swapaxes(R[:-1], 1, 2)


def test_tracks_follow_the_image_and_avoid_masks():
    tex = _texture(7)
    frames = [
        np.repeat(tex[40 + 2 * t : 280 + 2 * t, 60 + 3 * t : 380 + 3 * t, None], 3, axis=2) for t in range(6)
    ]
    mask = np.zeros((H, W), np.uint8)
    mask[:, :100] = 255
    tracks = track_features(frames, [mask] * 6)
    assert isinstance(tracks, FeatureTracks) and tracks.num_tracks > 100
    ia, ib = tracks.shared(0, 5)
    assert len(ia) > 100
    np.testing.assert_allclose(
        np.median(tracks.xy[0][ia] - tracks.xy[5][ib], axis=0), [15.0, 10.0], atol=0.05
    )
    # nothing on the "hand" (new corners may move by up to the 3 px sub-pixel search radius)
    assert all((xy[:, 0] >= 96.5).all() for xy in tracks.xy)
    assert np.mean(np.concatenate(tracks.xy)[:, 0] < 100) < 0.01
    assert all(np.all(np.diff(ids) > 0) for ids in tracks.ids)


def test_select_keyframes_by_flow_and_gap():
    # one track moving 1 px per frame (frames 0-9), then a static stretch (frames 10-29)
    xs = np.concatenate([np.arange(10.0), np.full(20, 9.0)])
    tracks = FeatureTracks(ids=[np.array([0])] * 30, xy=[np.array([[x, 0.0]]) for x in xs], num_tracks=1)
    keys = select_keyframes(tracks, width=100, min_flow=0.03, max_gap=6)
    assert keys.tolist() == [0, 3, 6, 9, 15, 21, 27, 29]
    lost = FeatureTracks(ids=[np.array([0, 1]), np.array([1, 2]), np.array([2, 3])],
                         xy=[np.zeros((2, 2))] * 3, num_tracks=4)  # fmt: skip
    assert select_keyframes(lost, width=100).tolist() == [0, 1, 2]  # half the tracks lost each frame


def test_colmap_poses_known_K(slow_scene):
    frames, ext = slow_scene
    poses = ColmapPoses()(frames, [None] * len(frames), K)
    assert poses.registered.all() and poses.focal is None and not poses.metric
    assert poses.info["pnp_frames"] > 0 and poses.info["keyframes"] < len(frames)
    err = np.degrees(geodesic_angle(_rel(poses.extrinsics[:, :3, :3]), _rel(ext[:, :3, :3])))
    assert np.median(err) < 0.1 and err.max() < 0.3
    centres = invert_se3(poses.extrinsics)[:, :3, 3]  # world = camera 0
    truth = (invert_se3(ext)[:, :3, 3] - invert_se3(ext)[0, :3, 3]) @ invert_se3(ext[0])[:3, :3]
    scale = np.linalg.norm(truth[-1]) / np.linalg.norm(centres[-1])
    np.testing.assert_allclose(centres * scale, truth, atol=0.02 * np.linalg.norm(truth[-1]))
    assert len(poses.points_world) > 100


def test_colmap_poses_self_calibrates_reproducibly(fast_scene):
    frames, ext = fast_scene
    a = ColmapPoses()(frames, [None] * len(frames), None)
    b = ColmapPoses()(frames, [None] * len(frames), None)
    assert a.focal == pytest.approx(200.0, rel=0.03)
    assert a.focal == b.focal
    np.testing.assert_array_equal(a.extrinsics, b.extrinsics)
    err = np.degrees(geodesic_angle(_rel(a.extrinsics[:, :3, :3]), _rel(ext[:, :3, :3])))
    assert np.median(err) < 0.2


def _projections(X: np.ndarray, ext: np.ndarray) -> np.ndarray:
    cam = X @ ext[:3, :3].T + ext[:3, 3]
    return cam[:, :2] / cam[:, 2:] * K[0, 0] + K[:2, 2]


def test_register_frame_and_triangulate_tracks():
    rng = np.random.default_rng(3)
    X = rng.uniform([-1, -1, 3], [1, 1, 5], (60, 3))
    exts = np.tile(np.eye(4), (3, 1, 1))
    for t in range(3):
        exts[t, :3, :3] = cv2.Rodrigues(np.array([0.0, 0.05 * t, 0.01 * t]))[0]
        exts[t, :3, 3] = [-0.2 * t, 0.02 * t, 0.0]
    ids = np.arange(60)
    xy = _projections(X, exts[2]) + rng.normal(0, 0.2, (60, 2))
    xy[:5] += 40.0  # outliers
    pose = register_frame(xy, ids, dict(enumerate(X)), K, exts[1])
    assert pose is not None
    assert np.degrees(geodesic_angle(pose[:3, :3], exts[2, :3, :3])) < 0.1
    np.testing.assert_allclose(pose[:3, 3], exts[2, :3, 3], atol=0.02)
    assert register_frame(xy, ids, {i: X[i] for i in range(8)}, K, exts[1]) is None  # too few points
    obs = {i: [(t, _projections(X[i : i + 1], exts[t])[0]) for t in range(3)] for i in range(60)}
    obs[60] = obs[0][:2]  # two views only: dropped
    obs[61] = [(t, xy + [0.0, 10.0 * t]) for t, xy in obs[1]]  # inconsistent: dropped
    pts = triangulate_tracks(obs, exts, K)
    np.testing.assert_allclose(pts, X, atol=1e-6)


def test_rotation_std_matches_the_spread_of_refits_and_refuses_weak_poses():
    """The covariance-based rotation deviation against the spread of PnP fits over noise draws; a pose on
    a small cluster of points is refused even with enough inliers."""
    rng = np.random.default_rng(5)
    pose = np.eye(4)
    pose[:3, :3] = cv2.Rodrigues(np.array([0.02, -0.1, 0.03]))[0]
    pose[:3, 3] = [0.1, -0.05, 0.2]
    world = invert_se3(pose)

    def points(n: int, spread: float) -> np.ndarray:
        cam = np.column_stack([rng.uniform(-spread, spread, (n, 2)) * 6.0, rng.uniform(5.0, 7.0, n)])
        return cam @ world[:3, :3].T + world[:3, 3]

    X = points(40, 0.4)
    clean = _projections(X, pose)
    predicted, angles = [], []
    for _ in range(60):
        x = clean + rng.normal(0, 0.5, clean.shape)
        fit = register_frame(x, np.arange(len(X)), dict(enumerate(X)), K, pose, max_rotation_std_deg=10.0)
        rvec, tvec = cv2.Rodrigues(fit[:3, :3])[0], fit[:3, 3:].copy()
        predicted.append(rotation_std_deg(X, x, K, rvec, tvec))
        angles.append(cv2.Rodrigues(fit[:3, :3] @ pose[:3, :3].T)[0][:, 0])
    spread = np.degrees(np.sqrt(np.linalg.eigvalsh(np.cov(np.array(angles).T)).max()))
    print(f"predicted {np.median(predicted):.4f} spread {spread:.4f}")
    assert np.median(predicted) == pytest.approx(spread, rel=0.35)
    assert np.median(predicted) < MAX_ROTATION_STD_DEG
    # 14 points in a patch of a few pixels: enough inliers, but the rotation is not determined
    Xc = points(14, 0.004)
    xc = _projections(Xc, pose) + rng.normal(0, 0.5, (14, 2))
    assert register_frame(xc, np.arange(14), dict(enumerate(Xc)), K, pose) is None
    assert (
        register_frame(xc, np.arange(14), dict(enumerate(Xc)), K, pose, max_rotation_std_deg=1e9) is not None
    )


def test_degenerate_inputs_are_refused_not_raised():
    """Correspondences on a handful of repeated positions make OpenCV's USAC assert (``!model.empty()``)
    for some draws: such pairs are left out, never raised. Frames almost entirely masked (hands covering
    the view) give `SfMError`, the documented fallback, not another exception."""
    rng = np.random.default_rng(0)
    raised = 0
    for _ in range(300):
        base = rng.uniform(0, 480, (4, 2)).round()
        p = base[rng.integers(0, 4, 30)]
        q = p + rng.normal(0, rng.choice([0.0, 0.1, 5.0]), p.shape) + rng.uniform(-20, 20, 2)
        tracks = FeatureTracks(ids=[np.arange(30)] * 2, xy=[p, q], num_tracks=30)
        try:
            cv2.findFundamentalMat(p, q, cv2.USAC_FAST, 0.5, 0.999, 200)
        except cv2.error:
            raised += 1
        assert all(pair.F.shape == (3, 3) for pair in verified_pairs(tracks, np.arange(2), overlap=1))
    print(f"OpenCV raised on {raised} of 300 degenerate pairs")
    frames = _scene([0.01, 0.03, 0.0], [0.04, 0.01, 0.02], n=8)[0]
    covered = np.full((H, W), 255, np.uint8)
    covered[:12, :12] = 0  # a corner of background left
    with pytest.raises(SfMError):
        ColmapPoses()(frames, [covered] * len(frames), None)


def _run_quietly(body: str) -> str:
    """Run ``body`` in a fresh Python (``_scene``, `ColmapPoses` and `SfMError` imported, native logs
    not shown) and return its stdout, checking that it exits 0 and writes nothing to fd 2."""
    script = (
        "import sys\n"
        f"sys.path.insert(0, {str(Path(__file__).parent)!r})\n"
        "from test_colmap_poses import _scene\n"
        "from handvla.perception.colmap_poses import ColmapPoses, SfMError\n" + body
    )
    env = {k: v for k, v in os.environ.items() if k != VERBOSE_ENV}
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stderr == "", res.stderr[-2000:]
    return res.stdout


def test_self_calibrated_poses_print_no_native_logs():
    """COLMAP's mapping and the focal's bundle adjustment write nothing to the terminal (fd 2)."""
    out = _run_quietly(
        "frames = _scene([0.01, 0.03, 0.0], [0.04, 0.01, 0.02], n=10)[0]\n"
        "poses = ColmapPoses()(frames, [None] * len(frames), None)\n"
        "print(poses.focal is not None and 'focal_pairs' in poses.info)\n"
    )
    assert out.strip() == "True"


def test_a_failed_mapping_prints_no_native_error():
    """Two frames a hair apart: COLMAP builds no model (and logs "Failed to create any sparse model" at
    ERROR level); the caller gets `SfMError` with our message, the terminal (fd 2) nothing."""
    out = _run_quietly(
        "frames = _scene([0.0, 0.0005, 0.0], [0.0005, 0.0, 0.0], n=6)[0]\n"
        "try:\n"
        "    ColmapPoses()(frames, [None] * len(frames), None)\n"
        "except SfMError as err:\n"
        "    print(err)\n"
    )
    assert "no reconstruction" in out, out
