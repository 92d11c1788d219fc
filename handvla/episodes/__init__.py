"""The VITRA-1M episode format: records, safe reading, numpy-1-compatible writing, validation,
dataset directories and the frame index (see each module)."""

from handvla.episodes.compare import value_differences, values_equal
from handvla.episodes.consistency import ConsistencyTolerances, consistency_problems
from handvla.episodes.dataset_dir import (
    DATASET_JSON,
    EPISODES_DIR,
    FRAME_INDEX_FILE,
    MANIFEST_FILE,
    DatasetDir,
    DatasetError,
    DatasetInfo,
    VideoSource,
    episode_id,
    list_episode_files,
    make_provenance,
    parse_episode_id,
    validate_dataset_name,
)
from handvla.episodes.errors import EpisodeError, EpisodeFileError
from handvla.episodes.frame_index import (
    FrameIndex,
    FrameIndexError,
    build_frame_index,
    frame_index_from_episodes,
    read_frame_index,
    sample_frames,
    write_frame_index,
)
from handvla.episodes.motion import camera_motion, hand_motion_maxima, kept_pairs, wrist_steps
from handvla.episodes.npy_io import (
    decode_episode_bytes,
    encode_episode_dict,
    read_episode,
    read_episode_dict,
    write_episode,
    write_episode_dict,
)
from handvla.episodes.records import SIDES, Caption, Episode, HandTrack, Side, other_side
from handvla.episodes.summary import format_summary, summarize_episode
from handvla.episodes.synthetic import make_synthetic_episode
from handvla.episodes.validate import FileCheck, check_episode_file, validate_paths

__all__ = [
    "DATASET_JSON",
    "EPISODES_DIR",
    "FRAME_INDEX_FILE",
    "MANIFEST_FILE",
    "SIDES",
    "Caption",
    "ConsistencyTolerances",
    "DatasetDir",
    "DatasetError",
    "DatasetInfo",
    "Episode",
    "EpisodeError",
    "EpisodeFileError",
    "FileCheck",
    "FrameIndex",
    "FrameIndexError",
    "HandTrack",
    "Side",
    "VideoSource",
    "build_frame_index",
    "camera_motion",
    "check_episode_file",
    "consistency_problems",
    "decode_episode_bytes",
    "encode_episode_dict",
    "episode_id",
    "format_summary",
    "frame_index_from_episodes",
    "hand_motion_maxima",
    "kept_pairs",
    "list_episode_files",
    "make_provenance",
    "make_synthetic_episode",
    "other_side",
    "parse_episode_id",
    "read_episode",
    "read_episode_dict",
    "read_frame_index",
    "sample_frames",
    "summarize_episode",
    "validate_dataset_name",
    "validate_paths",
    "value_differences",
    "values_equal",
    "wrist_steps",
    "write_episode",
    "write_episode_dict",
    "write_frame_index",
]
