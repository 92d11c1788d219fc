"""A kinematic hand fitted to 2D keypoints: rotations, wrist position and one hand size per track.

The hand is the `HandSkeleton`'s rigid kinematic tree, its rest offsets times a size factor ``s``
(one per track), posed by a wrist rotation, a wrist position and the finger joints of an anatomical
hand model:

* **index, middle, ring, pinky**: the base joint (MCP) flexes and spreads (2 degrees of freedom), the
  middle and last joints (PIP, DIP) only flex (hinges, 1 each); none twists about its bone. Each joint's
  axes are fixed in its rest frame: the twist axis along the rest bone it moves, the flexion axis
  ``bone × palm normal`` (so positive flexion curls the finger towards the palm), the spread axis the
  third one.
* **thumb**: 3 degrees of freedom per joint (its axes are not those of the palm), its twist held near
  zero by a prior (`THUMB_TWIST_SD`).

The fit minimises, by `scipy.optimize.least_squares`, a sum of squared residuals, each in units of its
own standard deviation:

* **reprojection**: each keypoint's pixel error through ``K`` over the hand's size in the image (the
  diagonal of its keypoint box) and over `KEYPOINT_SD`, through the soft-L1 robust loss applied to the
  keypoint's 2D error (``ρ(d) = 2(√(1 + d²) − 1)``), so that a misplaced keypoint costs linearly and
  does not drag the hand;
* **joint limits** (`JOINT_LIMITS_DEG`, the active ranges of motion of adult fingers): the amount by
  which a flexion or a spread leaves its range, over `LIMIT_SD`;
* **hand size**: ``log s`` over `HAND_SIZE_LOG_SD` (the spread of adult hand lengths), ``s = 1`` being a
  hand of `MEAN_HAND_LENGTH`;
* **video**: between consecutive frames of a track, the change of the wrist-relative joints (over
  `JOINT_STEP_SD`) and of the wrist's log depth (over `DEPTH_STEP_SD`).

With ``fit_root=False`` the wrist rotation, position and size are those of the starting pose and only
the fingers are fitted (the video lift of `handvla.perception.hand3d`).

Depth: a hand of known metric size covers a known number of pixels at each depth, so once ``s`` is
fixed the wrist depth follows from the keypoints and ``K`` (the perspective changes across the hand
inform ``s`` weakly; its prior decides the rest). A bone foreshortened in the image may point towards or
away from the camera; the fit keeps the side of its starting pose (`initial_state`: the IK of lifted
joints, e.g. MediaPipe's depths on the keypoint rays).

Constants and where they come from:

* `MEAN_HAND_LENGTH` = 0.1825 m and `HAND_SIZE_LOG_SD` = 0.066: adult hand length (wrist crease to the
  tip of the middle finger), British adults 19-65: men 50th percentile 190 mm (SD 10), women 175 mm
  (SD 9), pooled half and half (Pheasant & Haslegrave, *Bodyspace*, 3rd ed., table of hand
  dimensions). The keypoint detectors' wrist is at the crease, so this is the length of the fitted
  skeleton from its wrist to the middle fingertip.
* `JOINT_LIMITS_DEG`: active ranges of motion of the finger joints (MCP flexion -30..90°, spread
  ±25°, PIP -10..110°, DIP -10..90°; the ranges of the hand-constraint literature, e.g. Lin, Wu & Huang
  2000, with 10° of slack for the passive hyper-extension of relaxed hands).
* `KEYPOINT_SD` = 0.025 of the hand's image size: a quarter of a finger's width (a finger is about a
  tenth of the hand's length wide), the scale below which a keypoint is as good as any other on the
  same finger section.
* `JOINT_STEP_SD` = 0.05 (5 % of the hand's length, about 1 cm per frame) and `DEPTH_STEP_SD` = 0.05
  (5 % of the depth per frame): a hand at manipulation speed (up to about 0.3 m/s for the fingers) seen
  at 30 frames/s.
* `LIMIT_SD` = 5° and `THUMB_TWIST_SD` = 20°: how far a joint may leave its range, how much the thumb's
  joints twist about their bones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix
from scipy.spatial.transform import Rotation
from threadpoolctl import threadpool_limits

from handvla.hands.ik import solve_ik
from handvla.hands.joints import MANO_PARENTS, MANO_TIP_PARENTS
from handvla.hands.sides import Side, check_side
from handvla.hands.skeleton import HandSkeleton

MEAN_HAND_LENGTH = 0.1825
HAND_SIZE_LOG_SD = 0.066
KEYPOINT_SD = 0.025
LIMIT_SD = np.radians(5.0)
THUMB_TWIST_SD = np.radians(20.0)
JOINT_STEP_SD = 0.05
DEPTH_STEP_SD = 0.05
#: (flexion low, flexion high, spread half-range) in degrees, per joint level of the four fingers.
JOINT_LIMITS_DEG = {"mcp": (-30.0, 90.0, 25.0), "pip": (-10.0, 110.0, 0.0), "dip": (-10.0, 90.0, 0.0)}

_FINGER_BASES = (1, 4, 7, 10)  # MANO index, middle, pinky, ring bases
_THUMB = (13, 14, 15)
_ROOT_DOF = 6  # wrist rotation (3), wrist x / y on the normalised image plane and log depth (3)
LSMR_ITERATIONS = 20  # inner iterations per step of a track's sparse solve (steps are re-linearised anyway)


def _rodrigues(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` of rotation vectors ``(..., 3)`` (radians)."""
    theta = np.linalg.norm(rotvec, axis=-1)[..., None, None]
    k = np.zeros((*rotvec.shape[:-1], 3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -rotvec[..., 2], rotvec[..., 1], -rotvec[..., 0]
    k = k - np.swapaxes(k, -1, -2)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0, np.sin(safe) / safe)
    b = np.where(small, 0.5, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + a * k + b * (k @ k)


def hand_length(skeleton: HandSkeleton) -> float:
    """The flat skeleton's length (metres) from the wrist to the middle fingertip along its bones."""
    rows = [3, 4, 5, 15 + 2]  # middle base (MANO 4), 5, 6, then the middle tip
    return float(sum(np.linalg.norm(skeleton.offsets[r]) for r in rows))


def joint_axes(skeleton: HandSkeleton) -> np.ndarray:
    """Per MANO joint 1..15 the rows ``(flexion, spread, twist)`` ``(15, 3, 3)`` of its rest frame
    (module docstring), from the rest offsets of a right hand."""
    offsets = skeleton.offsets
    rest = np.zeros((16, 3))
    for j in range(1, 16):
        rest[j] = rest[MANO_PARENTS[j]] + offsets[j - 1]
    palm = np.cross(rest[1], rest[7])  # index base x pinky base: the palm side of a right hand
    palm /= np.linalg.norm(palm)
    axes = np.zeros((15, 3, 3))
    for j in range(1, 16):
        child = offsets[15 + MANO_TIP_PARENTS.index(j)] if j in MANO_TIP_PARENTS else offsets[j]
        twist = child / np.linalg.norm(child)
        flex = np.cross(twist, palm)
        flex /= np.linalg.norm(flex)
        axes[j - 1] = [flex, np.cross(twist, flex), twist]
    return axes


def _dof_layout() -> tuple[list[tuple[int, int]], np.ndarray, np.ndarray]:
    """Free (joint row, axis) pairs of the finger model and their (low, high) limits in radians
    (``±inf`` where unlimited)."""
    pairs, low, high = [], [], []
    for base in _FINGER_BASES:
        for level, name in enumerate(("mcp", "pip", "dip")):
            lo, hi, spread = JOINT_LIMITS_DEG[name]
            pairs.append((base - 1 + level, 0))
            low.append(lo), high.append(hi)
            if spread > 0:
                pairs.append((base - 1 + level, 1))
                low.append(-spread), high.append(spread)
    for j in _THUMB:
        for axis in range(3):
            pairs.append((j - 1, axis))
            low.append(-np.inf), high.append(np.inf)
    return pairs, np.radians(low), np.radians(high)


_PAIRS, _LOW, _HIGH = _dof_layout()
_POSE_DOF = len(_PAIRS)
_THUMB_TWIST = [k for k, (row, axis) in enumerate(_PAIRS) if row + 1 in _THUMB and axis == 2]
_LIMITED = np.isfinite(_LOW)
FRAME_DOF = _ROOT_DOF + _POSE_DOF


@dataclass(frozen=True)
class HandFit:
    """A fitted hand over ``T`` frames.

    Attributes:
        global_orient: ``(T, 3, 3)`` wrist rotation, VITRA's stored convention for the side.
        hand_pose: ``(T, 15, 3, 3)`` local finger rotations (right-hand MANO space).
        wrist: ``(T, 3)`` wrist position, metres, camera frame.
        scale: the size factor of the track (1 = a hand of `MEAN_HAND_LENGTH`).
        skeleton: the skeleton at that size (its offsets are the input's times the factor).
        joints: ``(T, 21, 3)`` the skeleton's joints (metres, camera frame, OpenPose order).
        reprojection_px: ``(T,)`` median keypoint reprojection error in pixels.
    """

    global_orient: np.ndarray
    hand_pose: np.ndarray
    wrist: np.ndarray
    scale: float
    skeleton: HandSkeleton
    joints: np.ndarray
    reprojection_px: np.ndarray


def initial_state(joints: np.ndarray, skeleton: HandSkeleton, side: Side) -> tuple[np.ndarray, np.ndarray]:
    """The fit's starting wrist rotations ``(T, 3, 3)`` and finger parameters ``(T, P)`` from lifted
    joints ``(T, 21, 3)`` (the IK's rotations expressed on the model's free axes)."""
    res = solve_ik(joints, skeleton, side=side, prior="swing")
    axes = joint_axes(skeleton)
    rotvec = Rotation.from_matrix(res.hand_pose.reshape(-1, 3, 3)).as_rotvec().reshape(-1, 15, 3)
    comps = np.einsum("jak,tjk->tja", axes, rotvec)  # on (flex, spread, twist)
    pose = np.stack([comps[:, row, axis] for row, axis in _PAIRS], axis=1)
    return res.global_orient, np.clip(pose, _LOW, _HIGH)


def _pose_matrices(pose: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Local rotations ``(T, 15, 3, 3)`` of finger parameters ``(T, P)``."""
    rotvec = np.zeros((len(pose), 15, 3))
    for k, (row, axis) in enumerate(_PAIRS):
        rotvec[:, row] += pose[:, k, None] * axes[row, axis]
    return _rodrigues(rotvec)


def fit_hand(
    keypoints_2d: np.ndarray,
    K: np.ndarray,
    skeleton: HandSkeleton,
    side: Side,
    init_joints: np.ndarray,
    weights: np.ndarray | None = None,
    linked: np.ndarray | None = None,
    max_nfev: int = 50,
    fit_root: bool = True,
) -> HandFit:
    """Fit the hand model (module docstring) to the keypoints of one track.

    Args:
        keypoints_2d: ``(T, 21, 2)`` pixels (OpenPose order) of ``T`` frames of one hand.
        K: ``(3, 3)`` pinhole intrinsics of those pixels.
        skeleton: rest offsets (any size: they are rescaled to `MEAN_HAND_LENGTH` before the fit).
        side: the hand's side (VITRA convention).
        init_joints: ``(T, 21, 3)`` starting joints (metres, camera frame), e.g. a lift on the rays.
        weights: ``(T, 21)`` keypoint weights in [0, 1] (1 when omitted).
        linked: ``(T - 1,)`` bool, whether frames ``t`` and ``t + 1`` are neighbours in time, whose change
            is then penalised (video); all True when omitted.
        max_nfev: evaluation budget of the solver.
        fit_root: False keeps the wrist rotation and position of the start (the IK of ``init_joints``)
            and the skeleton's own size, and fits the fingers only.

    Returns:
        `HandFit`.
    """
    check_side(side)
    uv = np.asarray(keypoints_2d, dtype=np.float64)
    T = len(uv)
    if T == 0 or uv.shape != (T, 21, 2):
        raise ValueError(f"keypoints_2d must be (T, 21, 2) with T >= 1, got {uv.shape}")
    problem = _Problem(uv, np.asarray(K, dtype=np.float64), skeleton, side, np.asarray(init_joints, float),
                       weights, linked)  # fmt: skip
    solver = (
        {"tr_solver": "lsmr", "tr_options": {"maxiter": LSMR_ITERATIONS}} if T > 1 else {"tr_solver": "exact"}
    )
    if not fit_root:
        problem.x0[-1] = np.log(hand_length(skeleton) / MEAN_HAND_LENGTH)
    problem.free(np.arange(0 if fit_root else _ROOT_DOF, FRAME_DOF), size=fit_root)
    with threadpool_limits(1):  # the same iterates on any machine; the vectors are too small to share
        fit = least_squares(problem.reduced_residuals, problem.reduce(problem.x0), jac=problem.jacobian,
                            method="trf", x_scale="jac", max_nfev=max_nfev, **solver)  # fmt: skip
    xs = problem.expand(fit.x)
    p, log_s = xs[:-1].reshape(T, FRAME_DOF), float(xs[-1])
    s = float(np.exp(log_s))
    root, pose, wrist = problem.pose(p)
    joints = problem.joints(root, pose, wrist, np.full(T, s))
    proj = problem.project(joints)
    sized = HandSkeleton(offsets=problem.base.offsets * s, mean_pose=skeleton.mean_pose)
    return HandFit(root, pose, wrist, s, sized, joints, np.median(np.linalg.norm(proj - uv, axis=-1), axis=1))


class _Problem:
    """The residuals of `fit_hand` and their Jacobian.

    Parameters: ``FRAME_DOF`` per frame (wrist rotation vector, applied before the starting rotation;
    wrist x / y on the normalised image plane and log depth; the finger parameters of `_PAIRS`), then the
    track's log size. The residuals of one frame depend on its own parameters and the size only; the
    temporal ones are linear in the wrist-relative joints and the log depths of two neighbours. The
    Jacobian is therefore built from one batched evaluation of every frame with each of its parameters
    (and the size) moved by a finite step, and the temporal rows from the joints' derivatives.
    """

    STEP = 1e-6

    def __init__(self, uv, K, skeleton, side, init_joints, weights, linked):
        T = len(uv)
        self.T, self.uv, self.side = T, uv, side
        self.focal, self.centre = np.array([K[0, 0], K[1, 1]]), K[:2, 2]
        self.w = np.ones((T, 21)) if weights is None else np.asarray(weights, dtype=np.float64)
        self.base = HandSkeleton(offsets=skeleton.offsets * (MEAN_HAND_LENGTH / hand_length(skeleton)),
                                 mean_pose=np.broadcast_to(np.eye(3), (15, 3, 3)).copy())  # fmt: skip
        self.axes = joint_axes(self.base)
        self.root0, pose0 = initial_state(init_joints, self.base, side)
        depth0 = np.maximum(init_joints[:, 0, 2], 1e-3)
        self.size_px = np.linalg.norm(uv.max(1) - uv.min(1), axis=-1).clip(1.0)
        x0 = np.zeros((T, FRAME_DOF))
        x0[:, 3:5] = init_joints[:, 0, :2] / depth0[:, None]
        x0[:, 5] = np.log(depth0)
        x0[:, _ROOT_DOF:] = pose0
        self.x0 = np.concatenate([x0.ravel(), [0.0]])
        self.steps = T - 1
        self.link = np.ones(T - 1) if linked is None else np.asarray(linked, dtype=np.float64).reshape(T - 1)

    def free(self, per_frame: np.ndarray, size: bool) -> None:
        """Fit only the per-frame parameters ``per_frame`` (indices into a frame's) and, with ``size``,
        the size; the others stay at `x0`."""
        self.free_k, self.free_size = np.asarray(per_frame, dtype=int), bool(size)
        mask = np.zeros((self.T, FRAME_DOF), dtype=bool)
        mask[:, self.free_k] = True
        self.mask = np.concatenate([mask.ravel(), [self.free_size]])

    def reduce(self, x: np.ndarray) -> np.ndarray:
        return x[self.mask]

    def expand(self, x: np.ndarray) -> np.ndarray:
        out = self.x0.copy()
        out[self.mask] = x
        return out

    def reduced_residuals(self, x: np.ndarray) -> np.ndarray:
        return self.residuals(self.expand(x))

    def pose(self, p: np.ndarray, frames: np.ndarray | None = None):
        frames = np.arange(self.T) if frames is None else frames
        root = _rodrigues(p[:, :3]) @ self.root0[frames]
        z = np.exp(p[:, 5])
        wrist = np.stack([p[:, 3] * z, p[:, 4] * z, z], axis=-1)
        return root, _pose_matrices(p[:, _ROOT_DOF:], self.axes), wrist

    def joints(self, root, pose, wrist, s):
        rel = self.base.forward(root, pose, np.zeros((len(root), 3)), side=self.side)
        return wrist[:, None] + s[:, None, None] * rel

    def project(self, joints):
        return joints[..., :2] / np.maximum(joints[..., 2:], 1e-6) * self.focal + self.centre

    def frame_terms(self, p: np.ndarray, log_s: np.ndarray, frames: np.ndarray):
        """Per (frame, parameter vector) row: the frame's residuals ``(N, R)``, its wrist-relative joints
        over the hand's length ``(N, 63)`` and its log depth ``(N,)``."""
        s = np.exp(log_s)
        root, pose, wrist = self.pose(p, frames)
        joints = self.joints(root, pose, wrist, s)
        err = (self.project(joints) - self.uv[frames]) / (self.size_px[frames, None, None] * KEYPOINT_SD)
        d = np.linalg.norm(err, axis=-1)
        gain = np.sqrt(2.0 * (np.sqrt(1.0 + d * d) - 1.0)) / np.maximum(d, 1e-9)
        reproj = err * (gain * np.sqrt(self.w[frames]))[..., None]
        q = p[:, _ROOT_DOF:]
        over = (np.maximum(q - _HIGH, 0.0) + np.minimum(q - _LOW, 0.0))[:, _LIMITED]
        terms = [reproj.reshape(len(p), -1), over / LIMIT_SD, q[:, _THUMB_TWIST] / THUMB_TWIST_SD]
        res = np.concatenate(terms, 1)
        rel = ((joints - joints[:, :1]) / (s * MEAN_HAND_LENGTH)[:, None, None]).reshape(len(p), -1)
        return res, rel, p[:, 5]

    def _split(self, x):
        return x[:-1].reshape(self.T, FRAME_DOF), float(x[-1])

    def _temporal(self, rel, logz):
        return [(np.diff(rel, axis=0) * (self.link / JOINT_STEP_SD)[:, None]).ravel(),
                np.diff(logz) * self.link / DEPTH_STEP_SD]  # fmt: skip

    def residuals(self, x: np.ndarray) -> np.ndarray:
        p, log_s = self._split(x)
        res, rel, logz = self.frame_terms(p, np.full(self.T, log_s), np.arange(self.T))
        parts = [res.ravel(), [log_s / HAND_SIZE_LOG_SD]]
        if self.steps:
            parts += self._temporal(rel, logz)
        return np.concatenate(parts)

    def jacobian(self, x: np.ndarray):
        """The Jacobian of `residuals` with respect to the free parameters (`free`), at the reduced
        ``x``."""
        T, ks, with_s = self.T, self.free_k, self.free_size
        m = len(ks)
        p, log_s = self._split(self.expand(x))
        n_batch = 1 + m + int(with_s)
        frames = np.tile(np.arange(T), n_batch)
        batch = np.tile(p, (n_batch, 1, 1))
        log_sizes = np.full((n_batch, T), log_s)
        for j, k in enumerate(ks):
            batch[j + 1, :, k] += self.STEP
        if with_s:
            log_sizes[-1] += self.STEP
        res, rel, _ = self.frame_terms(batch.reshape(-1, FRAME_DOF), log_sizes.ravel(), frames)
        R = res.shape[1]
        res, rel = res.reshape(n_batch, T, R), rel.reshape(n_batch, T, 63)
        d_res = np.moveaxis((res[1:] - res[0]) / self.STEP, 0, -1)  # (T, R, free columns of a frame)
        d_rel = np.moveaxis((rel[1:] - rel[0]) / self.STEP, 0, -1)
        rows, cols, vals = [], [], []

        def add(row0: np.ndarray, col: np.ndarray, block: np.ndarray) -> None:
            """``block (T_, B, n_cols)`` at rows ``row0[t] + b`` and columns ``col[t, c]``."""
            tt, bb, cc = np.meshgrid(np.arange(block.shape[0]), np.arange(block.shape[1]),
                                     np.arange(block.shape[2]), indexing="ij")  # fmt: skip
            rows.append((row0[tt] + bb).ravel())
            cols.append(col[tt, cc].ravel())
            vals.append(block.ravel())

        own = np.arange(T)[:, None] * m + np.arange(m)[None]
        cols_t = np.concatenate([own, np.full((T, 1), T * m)], axis=1) if with_s else own
        add(np.arange(T) * R, cols_t, d_res)
        if with_s:
            add(np.array([T * R]), np.array([[T * m]]), np.full((1, 1, 1), 1.0 / HAND_SIZE_LOG_SD))
        if self.steps:
            r0 = T * R + 1
            g = (self.link / JOINT_STEP_SD)[:, None, None]
            step_rows = r0 + np.arange(self.steps) * 63
            add(step_rows, cols_t[1:], g * d_rel[1:])
            add(step_rows, cols_t[:-1], -g * d_rel[:-1])
            depth = np.flatnonzero(ks == 5)
            if depth.size:
                r1 = r0 + self.steps * 63
                gz = (self.link / DEPTH_STEP_SD)[:, None, None]
                one = np.ones((self.steps, 1, 1))
                add(r1 + np.arange(self.steps), own[1:, depth], gz * one)
                add(r1 + np.arange(self.steps), own[:-1, depth], -gz * one)
        n_rows = T * R + 1 + self.steps * 64
        jac = coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(n_rows, T * m + int(with_s))).tocsr()  # fmt: skip
        return jac if T > 1 else jac.toarray()
