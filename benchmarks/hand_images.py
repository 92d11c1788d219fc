"""Single-image hands on annotated images: detection recall, sides, 2D and 3D error, false hands.

    .venv/bin/python benchmarks/hand_images.py [--data ../shared/data] [--confidence 0.3] [--per-hand]
        [--hands 'mediapipe?FLAG&...'] [--split both|tuning|test] [--wild benchmarks/wild_hands/images]
        [--only NAME,...]

Runs the path of ``handvla hands`` (`handvla.perception.image_hands.estimate_hands`) on

* ``hand_images/interhand2.6m``: studio frames with 3D joints and cameras (true ``K``; 42 joints per
  image, right 0-20 and left 21-41, each hand thumb tip->base ... pinky tip->base, wrist last);
* ``hand_images/freihand`` (right hands) and ``hand_images/onehand10k`` (side not annotated): COCO-style
  21 2D keypoints in OpenPose order with a visibility flag, no camera (the default FoV is used);
* ``vitra_example/images`` with their state files (``fov_x`` gives ``K``): the reference hand's 21 joints
  are the default skeleton's forward kinematics of the file's ``global_orient`` / ``hand_pose`` at its
  ``transl`` (no MANO model here), so only its wrist and rotation are compared in 3D;
* every frame of the VITRA example clip (egocentric, moving head camera, the right hand picking up a
  spray bottle), each as a single image, against the official annotation: its camera-space right-hand
  joints projected with its intrinsics scaled to the clip's width give the 2D keypoints and the wrist
  depth, its camera-space wrist rotation the rotation (HaWoR's labels, not motion capture: no
  root-relative figure); the annotation has no left hand, so any left hand found is a false hand;
* ``mosaics``: the dev images above, four at a time, letterboxed into the cells of a 2x2 mosaic with
  their annotations (2D figures only): images with three to five hands, which must all be found;
* the test split, ``benchmarks/wild_hands/annotations.json``: in-the-wild photos from public GitHub
  repositories' demo and example images (hand-object frames, people holding things, several people,
  conductors, ...), one source per repository (``wild-<repo>``), every visible hand boxed by hand with
  its side where it can be told; box only (no keypoints, no camera: the default FoV). The images are not
  committed: ``benchmarks/wild_hands/fetch_images.py`` materialises them under ``--wild`` (default
  ``benchmarks/wild_hands/images``); without them the test split is skipped with a one-line message.

Per annotated hand: **detected** when a found hand's 2D wrist and four finger MCPs (keypoints 0, 5, 9,
13, 17) all lie inside the box of the annotated keypoints (COCO sources: the annotated bbox) grown by a
quarter of its longer side on every edge; annotated and found hands are paired one to one (Hungarian on
the mean keypoint distance among the pairs that pass; box-only hands: the distance of the found wrist
and MCPs' mean to the box centre). Of the detected: **side** correct (where the source annotates it),
**2D error / size** (mean pixel distance over the visible annotated keypoints over the square root of
the box area; ``-`` for box-only hands), and with the true ``K``: **root-relative** 21-joint error (mm,
no rotation alignment) and **wrist depth** error (% of the true depth). VITRA: **wrist rotation** error
(degrees, stored convention). A found hand paired with no annotated hand is a **false hand**. Figures
are medians over hands per source, with the seconds per image of the search and the 3D fit.

The sources are split by source into a **tuning** split (`TUNING`: the search's thresholds were set
on them) and a **test** split (`TEST`: held out; a new source goes here first and no threshold is set
on it), each printed on its own; in the tuning split the line ``all`` pools the single images (the dev
set, `SOURCES`) and the mosaics and the clip's frames follow on lines of their own; in the test split
it pools the test sources. Under each ``all`` line, its hands found by size (the annotated box's longer
side, `SIZE_BINS`): where the search loses hands. ``--hands`` takes the search's spec as ``handvla
hands --hands`` does (`handvla.perception.search_config`), e.g. ``mediapipe?body=on`` for the search
with the body pose or ``mediapipe?fast``; ``--only`` keeps the images whose source or file name
contains one of its comma-separated names (``--only wild-romp,ski.jpg``).
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from handvla.episodes import read_episode
from handvla.episodes.npy_io import decode_episode_bytes
from handvla.geometry import geodesic_angle, intrinsics_from_fov, intrinsics_matrix, project
from handvla.hands.joints import OPENPOSE_PALM
from handvla.inference.state_file import load_image
from handvla.perception.hand3d import default_skeleton
from handvla.perception.image_hands import DEFAULT_FOV_X_DEG, ImageHand, estimate_hands
from handvla.perception.search_config import search_config_from_spec
from handvla.video.reader import VideoReader

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
BOX_MARGIN = 0.25  # of the box's longer side, added on every edge
SOURCES = ("interhand2.6m", "freihand", "onehand10k", "vitra_example")  # the dev set, pooled in "all"
EXTRA_SOURCES = ("mosaics", "vitra_clip")  # reported after the pooled line, on their own
TUNING = SOURCES + EXTRA_SOURCES
WILD_ANNOTATIONS = Path(__file__).resolve().parent / "wild_hands" / "annotations.json"
WILD_IMAGES = WILD_ANNOTATIONS.parent / "images"  # what wild_hands/fetch_images.py writes
WILD = json.loads(WILD_ANNOTATIONS.read_text()) if WILD_ANNOTATIONS.is_file() else []
TEST = tuple(source["source"] for source in WILD)  # held out: the in-the-wild photos, box only
GRID_CELL = 320  # px, the side of one image's square in a mosaic
SIZE_BINS = (32.0, 64.0, 128.0)  # px, the hand sizes the pooled lines break the found hands down by
CLIP = "03cc49c3-a7d1-445b-9a2a-545c4fae6843"


@dataclass
class TrueHand:
    """One annotated hand: ``keypoints_2d (21, 2)`` px and ``visible (21,)`` (both None for a box-only
    hand), ``box (4,)`` x0 y0 x1 y1, ``side`` (None when not annotated), ``joints_cam (21, 3)`` m (None
    without 3D), ``global_orient`` (3, 3) (VITRA only)."""

    keypoints_2d: np.ndarray | None
    visible: np.ndarray | None
    box: np.ndarray
    side: str | None = None
    joints_cam: np.ndarray | None = None
    global_orient: np.ndarray | None = None


@dataclass
class TrueImage:
    source: str
    path: Path
    K: np.ndarray | None
    hands: list[TrueHand] = field(default_factory=list)
    joints_3d: bool = False  # whether the root-relative joint error is meaningful
    frame: int | None = None  # ``path`` is a video and this its frame
    cells: tuple[tuple[TrueImage, float, float, float], ...] = ()  # a mosaic: (image, scale, x0, y0)

    @property
    def name(self) -> str:
        if self.cells:
            return "+".join(cell.name for cell, *_ in self.cells)
        return self.path.name if self.frame is None else f"{self.path.name}#{self.frame}"


def read_pixels(image: TrueImage) -> np.ndarray:
    """The RGB ``(H, W, 3)`` uint8 pixels of ``image`` (one decoded frame when it is a video's)."""
    if image.cells:
        mosaic = np.zeros((2 * GRID_CELL, 2 * GRID_CELL, 3), dtype=np.uint8)
        for cell, scale, x0, y0 in image.cells:
            pixels = read_pixels(cell)
            h, w = (round(n * scale) for n in pixels.shape[:2])
            resized = cv2.resize(pixels, (w, h), interpolation=cv2.INTER_AREA)
            mosaic[int(y0) : int(y0) + h, int(x0) : int(x0) + w] = resized
        return mosaic
    if image.frame is None:
        return np.asarray(load_image(image.path)[0])
    with VideoReader(image.path) as video:
        return video.frame(image.frame)


def _points_box(points: np.ndarray) -> np.ndarray:
    return np.concatenate([points.min(0), points.max(0)])


def _interhand_to_openpose(joints: np.ndarray) -> np.ndarray:
    """InterHand's per-hand order (each finger tip->base, thumb first, wrist last) -> OpenPose."""
    order = [20] + [4 * f + 3 - k for f in range(5) for k in range(4)]
    return joints[order]


def interhand(root: Path) -> list[TrueImage]:
    data = json.loads((root / "test_interhand2.6m_data.json").read_text())
    cameras = json.loads((root / "test_interhand2.6m_camera.json").read_text())
    joints = json.loads((root / "test_interhand2.6m_joint_3d.json").read_text())
    out = []
    for info in data["images"]:
        capture, cam, frame = str(info["capture"]), info["camera"], str(info["frame_idx"])
        c = cameras[capture]
        R = np.asarray(c["camrot"][cam], dtype=np.float64)
        centre = np.asarray(c["campos"][cam], dtype=np.float64)
        K = intrinsics_matrix(*c["focal"][cam], *c["princpt"][cam])
        record = joints[capture][frame]
        world = np.asarray(record["world_coord"], dtype=np.float64)
        valid = np.asarray(record["joint_valid"], dtype=bool).reshape(-1)
        image = TrueImage("interhand2.6m", root / info["file_name"], K, joints_3d=True)
        for side, first in (("right", 0), ("left", 21)):
            ok = valid[first : first + 21]
            if not ok.all():
                continue
            cam_joints = _interhand_to_openpose((world[first : first + 21] - centre) @ R.T) / 1000.0
            uv = project(cam_joints, K)
            image.hands.append(TrueHand(uv, np.ones(21, bool), _points_box(uv), side, cam_joints))
        out.append(image)
    return out


def coco(root: Path, annotation: str, source: str, side: str | None) -> list[TrueImage]:
    data = json.loads((root / annotation).read_text())
    images = {info["id"]: TrueImage(source, root / info["file_name"], None) for info in data["images"]}
    for ann in data["annotations"]:
        kp = np.asarray(ann["keypoints"], dtype=np.float64).reshape(21, 3)
        visible = kp[:, 2] > 0
        if not visible.any():
            continue
        x, y, w, h = ann["bbox"]
        images[ann["image_id"]].hands.append(
            TrueHand(kp[:, :2], visible, np.array([x, y, x + w, y + h]), side)
        )
    return list(images.values())


def vitra_examples(root: Path) -> list[TrueImage]:
    skeleton = default_skeleton()
    out = []
    for state_path in sorted(root.glob("*.npy")):
        image_path = next(p for p in sorted(root.glob(f"{state_path.stem}.*")) if p.suffix != ".npy")
        state = decode_episode_bytes(state_path.read_bytes(), state_path)
        image, _ = load_image(image_path)
        K = intrinsics_from_fov(np.radians(float(state["fov_x"])), (image.height, image.width))
        true = TrueImage("vitra_example", image_path, K)
        for side in ("left", "right"):
            if not state[side]:
                continue
            hand = state[side][0]
            glob = np.asarray(hand["global_orient"], dtype=np.float64)
            pose = np.asarray(hand["hand_pose"], dtype=np.float64)
            wrist = np.asarray(hand["transl"], dtype=np.float64)
            joints = skeleton.forward(glob[None], pose[None], wrist[None], side=side)[0]
            uv = project(joints, K)
            true.hands.append(TrueHand(uv, np.ones(21, bool), _points_box(uv), side, joints, glob))
        out.append(true)
    return out


def vitra_clip(root: Path) -> list[TrueImage]:
    video = root / f"{CLIP}.mp4"
    ref = read_episode(root / f"Ego4D_{CLIP}_ep_example.npy")
    with VideoReader(video) as reader:
        width = reader.width
    K = ref.intrinsics.copy()
    K[:2] *= width / (2.0 * ref.intrinsics[0, 2])  # the annotation's intrinsics are for the original size
    out = []
    for index in range(ref.num_frames):
        true = TrueImage("vitra_clip", video, K, frame=index)
        if ref.kept("right")[index]:
            joints = ref.right.joints_camspace[index].astype(np.float64)
            uv = project(joints, K)
            orient = ref.right.global_orient_camspace[index].astype(np.float64)
            true.hands.append(TrueHand(uv, np.ones(21, bool), _points_box(uv), "right", joints, orient))
        out.append(true)
    return out


def mosaics(images: list[TrueImage]) -> list[TrueImage]:
    """The dev images four at a time (the sources taken in turn), each letterboxed into a `GRID_CELL`
    square of a 2x2 mosaic, with their annotated hands moved there; no camera (the default FoV) and 2D
    figures only, since the cells' cameras differ. Images with three or four hands, which the search
    must all find."""
    by_source = [[im for im in images if im.source == source] for source in SOURCES]
    order = [im for group in itertools.zip_longest(*by_source) for im in group if im is not None]
    out = []
    for first in range(0, len(order), 4):
        cells, hands = [], []
        for k, image in enumerate(order[first : first + 4]):
            w, h = _size(image)
            scale = GRID_CELL / max(w, h)
            x0 = (k % 2) * GRID_CELL + (GRID_CELL - round(w * scale)) // 2
            y0 = (k // 2) * GRID_CELL + (GRID_CELL - round(h * scale)) // 2
            cells.append((image, scale, float(x0), float(y0)))
            for true in image.hands:
                uv = true.keypoints_2d * scale + [x0, y0]
                box = true.box * scale + [x0, y0, x0, y0]
                hands.append(TrueHand(uv, true.visible, box, true.side))
        out.append(TrueImage("mosaics", cells[0][0].path, None, hands, cells=tuple(cells)))
    return out


def wild(images_dir: Path, sources: list[dict] = WILD) -> list[TrueImage]:
    """The test split's box-only photos (`WILD_ANNOTATIONS`) found under ``images_dir/SOURCE/PATH``;
    one line saying how many are missing when some are (they are left out)."""
    out, missing = [], 0
    for source in sources:
        for info in source["images"]:
            path = images_dir / source["source"] / info["path"]
            if not path.is_file():
                missing += 1
                continue
            image = TrueImage(source["source"], path, None)
            for hand in info["hands"]:
                box = np.asarray(hand["box"], dtype=np.float64)
                image.hands.append(TrueHand(None, None, box, hand["side"]))
            out.append(image)
    if missing:
        total = sum(len(source["images"]) for source in sources)
        print(f"test split: {missing} of {total} images missing under {images_dir} "
              f"(benchmarks/wild_hands/fetch_images.py fetches them); left out")  # fmt: skip
    return out


def _size(image: TrueImage) -> tuple[int, int]:
    """``(width, height)`` of a still image as read (after the EXIF transpose)."""
    return load_image(image.path)[0].size


def load_sources(data: Path) -> list[TrueImage]:
    images = []
    hand_images = data / "hand_images"
    if (hand_images / "interhand2.6m").is_dir():
        images += interhand(hand_images / "interhand2.6m")
    if (hand_images / "freihand").is_dir():
        images += coco(hand_images / "freihand", "test_freihand.json", "freihand", "right")
    if (hand_images / "onehand10k").is_dir():
        images += coco(hand_images / "onehand10k", "test_onehand10k.json", "onehand10k", None)
    if (data / "vitra_example" / "images").is_dir():
        images += vitra_examples(data / "vitra_example" / "images")
    images += mosaics(images)
    if (data / "vitra_example" / f"{CLIP}.mp4").is_file():
        images += vitra_clip(data / "vitra_example")
    return images


def _grown(box: np.ndarray) -> np.ndarray:
    margin = BOX_MARGIN * float((box[2:] - box[:2]).max())
    return np.concatenate([box[:2] - margin, box[2:] + margin])


def passes(found: ImageHand, true: TrueHand) -> bool:
    """Whether ``found``'s wrist and MCPs lie inside ``true``'s box grown by `BOX_MARGIN`."""
    box = _grown(true.box)
    pts = found.keypoints_2d[list(OPENPOSE_PALM)]
    return bool(np.all((pts >= box[:2]) & (pts <= box[2:])))


def _distance(found: ImageHand, true: TrueHand) -> float:
    """Mean distance over ``true``'s visible keypoints (px); box only: of the found wrist and MCPs'
    mean to the box centre."""
    if true.keypoints_2d is None:
        centre = (true.box[:2] + true.box[2:]) / 2
        return float(np.linalg.norm(found.keypoints_2d[list(OPENPOSE_PALM)].mean(0) - centre))
    return float(np.linalg.norm(found.keypoints_2d - true.keypoints_2d, axis=1)[true.visible].mean())


def pair(found: list[ImageHand], true: list[TrueHand]) -> list[tuple[int, int]]:
    """One-to-one (found, true) pairs among those that `passes`, by least `_distance`."""
    if not found or not true:
        return []
    cost = np.full((len(found), len(true)), 1e9)
    for i, f in enumerate(found):
        for j, t in enumerate(true):
            if passes(f, t):
                cost[i, j] = _distance(f, t)
    rows, cols = linear_sum_assignment(cost)
    return [(int(i), int(j)) for i, j in zip(rows, cols, strict=True) if cost[i, j] < 1e9]


@dataclass
class HandResult:
    source: str
    image: str
    side: str | None
    detected: bool
    side_ok: bool | None = None
    err_2d: float | None = None
    root_mm: float | None = None
    depth_pct: float | None = None
    rot_deg: float | None = None
    box_only: bool = False  # annotated by a box alone: no 2D keypoint error
    size_px: float = 0.0  # the annotated box's longer side


def evaluate(image: TrueImage, found: list[ImageHand]) -> tuple[list[HandResult], int]:
    """Per annotated hand results and the number of false hands of one image."""
    pairs = dict((j, i) for i, j in pair(found, image.hands))
    results = []
    for j, true in enumerate(image.hands):
        res = HandResult(image.source, image.name, true.side, j in pairs)
        res.box_only = true.keypoints_2d is None
        res.size_px = float(max(true.box[2] - true.box[0], true.box[3] - true.box[1]))
        if res.detected:
            f = found[pairs[j]]
            res.side_ok = None if true.side is None else f.side == true.side
            x0, y0, x1, y1 = true.box
            if true.keypoints_2d is not None:
                area = max((x1 - x0) * (y1 - y0), 1.0)
                res.err_2d = _distance(f, true) / float(np.sqrt(area))
            if true.joints_cam is not None:
                res.depth_pct = float(
                    100 * abs(f.joints_cam[0, 2] - true.joints_cam[0, 2]) / true.joints_cam[0, 2]
                )
                if image.joints_3d:
                    rel = (f.joints_cam - f.joints_cam[0]) - (true.joints_cam - true.joints_cam[0])
                    res.root_mm = float(1000 * np.linalg.norm(rel, axis=1).mean())
            if true.global_orient is not None and res.side_ok:
                res.rot_deg = float(np.degrees(geodesic_angle(f.global_orient, true.global_orient)))
        results.append(res)
    return results, len(found) - len(pairs)


def median_text(values: list[float | None], fmt: str) -> str:
    vals = [v for v in values if v is not None]
    return format(float(np.median(vals)), fmt) if vals else "n/a"


def summary_line(name: str, hands: list[HandResult], n_images: int, false_hands: int, seconds: float) -> str:
    det = [h for h in hands if h.detected]
    sided = [h for h in det if h.side_ok is not None]
    recall = 100 * len(det) / max(len(hands), 1)
    per_image = false_hands / max(n_images, 1)
    err_2d = "-" if hands and all(h.box_only for h in hands) else median_text([h.err_2d for h in det], ".3f")
    return (
        f"{name:21s} {n_images:3d} img  detected {len(det):2d}/{len(hands):2d} ({recall:5.1f} %)  "
        f"side {sum(h.side_ok for h in sided):2d}/{len(sided):2d}  "
        f"2D err/size {err_2d:>5s}  "
        f"root-rel {median_text([h.root_mm for h in det], '.1f'):>5s} mm  "
        f"wrist depth {median_text([h.depth_pct for h in det], '.1f'):>5s} %  "
        f"wrist rot {median_text([h.rot_deg for h in det], '.1f'):>5s} deg  "
        f"false {false_hands:2d} ({per_image:.2f}/img)  {seconds / max(n_images, 1):.2f} s/img"
    )


def size_line(hands: list[HandResult], bins: tuple[float, ...] = SIZE_BINS) -> str:
    """The hands found of those annotated, by the annotated box's longer side in the ranges that
    ``bins`` (px, increasing) bound: ``by hand size: < 32 px 3/10, 32-64 px ...``."""
    edges = (0.0, *bins, float("inf"))
    parts = []
    for lo, hi in itertools.pairwise(edges):
        group = [h for h in hands if lo <= h.size_px < hi]
        label = (
            f"< {hi:g} px" if lo == 0.0 else f">= {lo:g} px" if hi == float("inf") else f"{lo:g}-{hi:g} px"
        )
        parts.append(f"{label} {sum(h.detected for h in group)}/{len(group)}")
    return "  by hand size: " + ", ".join(parts)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", type=Path, default=DATA)
    parser.add_argument("--confidence", type=float, default=0.3)
    parser.add_argument("--per-hand", action="store_true", help="also print one line per annotated hand")
    parser.add_argument("--hands", default="mediapipe", help="the search's spec, as handvla hands --hands")
    parser.add_argument("--wild", type=Path, default=WILD_IMAGES, help="the test split's photos")
    parser.add_argument("--split", choices=("both", "tuning", "test"), default="both")
    parser.add_argument(
        "--only", help="keep the images whose source or file name contains one of these (comma-separated)"
    )
    args = parser.parse_args()
    config = search_config_from_spec(args.hands)
    images = (load_sources(args.data) if args.split != "test" else []) + (
        wild(args.wild) if args.split != "tuning" else []
    )
    if args.only:
        names = [name for name in args.only.split(",") if name]
        images = [i for i in images if any(n in i.source or n in i.path.name for n in names)]
    if not images:
        raise SystemExit(
            f"no annotated images under {args.data}" + (f" matching --only {args.only}" if args.only else "")
        )
    per_source: dict[str, tuple[list[HandResult], int, int, float]] = {}
    for image in images:
        rgb = read_pixels(image)
        K = (
            image.K
            if image.K is not None
            else intrinsics_from_fov(np.radians(DEFAULT_FOV_X_DEG), rgb.shape[:2])
        )
        start = time.perf_counter()
        found = estimate_hands(rgb, K, confidence=args.confidence, config=config)
        seconds = time.perf_counter() - start
        results, false = evaluate(image, found)
        hands, n_false, n_images, total = per_source.get(image.source, ([], 0, 0, 0.0))
        per_source[image.source] = (hands + results, n_false + false, n_images + 1, total + seconds)
        if args.per_hand:
            for r in results:
                print(f"  {r.source}/{r.image} {r.side}: detected {r.detected} side_ok {r.side_ok} "
                      f"2d {r.err_2d} root {r.root_mm} depth {r.depth_pct} rot {r.rot_deg}")  # fmt: skip
            sides = [(f.side, round(f.score, 2)) for f in found]
            print(f"  {image.source}/{image.name}: found {sides}, false {false}")
    print(f"--hands {args.hands}, confidence {args.confidence:g}; medians over detected hands")
    print("tuning split (the search's thresholds were set on these sources)")
    print_split(per_source, SOURCES, EXTRA_SOURCES)
    print("test split (held out: new sources go here first)")
    if any(source in per_source for source in TEST):
        print_split(per_source, TEST, ())
    else:
        print("  (no test images here)")


def print_split(
    per_source: dict[str, tuple[list[HandResult], int, int, float]],
    pooled_sources: tuple[str, ...],
    own_sources: tuple[str, ...],
) -> None:
    """One line per source of ``pooled_sources``, their pooled line ``all``, then one line per source of
    ``own_sources``; sources without images are left out."""
    pooled: list[HandResult] = []
    pooled_false = pooled_images = 0
    pooled_time = 0.0
    for source in pooled_sources:
        if source not in per_source:
            continue
        hands, false, n_images, seconds = per_source[source]
        print(summary_line(source, hands, n_images, false, seconds))
        pooled += hands
        pooled_false += false
        pooled_images += n_images
        pooled_time += seconds
    print(summary_line("all", pooled, pooled_images, pooled_false, pooled_time))
    if pooled:
        print(size_line(pooled))
    for source in own_sources:
        if source in per_source:
            hands, false, n_images, seconds = per_source[source]
            print(summary_line(source, hands, n_images, false, seconds))


if __name__ == "__main__":
    main()
