"""The UW-IS Occluded layout (spec §6.1, §7; docs/FORMATS.md), shared by the scene writer and the UW-IS reader.

Layout (after the authors' ``reorganizeUWISOccluded.sh``)::

    <root>/dataset.yaml                       optional (our generated scenes): classes, intrinsics, generator, ...
    <root>/<video_id>/images/<fid>_rgb.png    8-bit RGB, 1280 x 720 (UW-IS)
    <root>/<video_id>/images/<fid>_depth.png  uint16 millimetres, aligned to colour, 0 = invalid
    <root>/<video_id>/images/<fid>_labels.png 8-bit grey, 0 = background, k > 0 = instance id
    <root>/<video_id>/images/<fid>_poses.yaml mapping object_name -> {label: k, ...}

The video id encodes the recording conditions (the spec §7 table :data:`UWIS_VIDEO_CELLS`): environment
(warehouse < 167 <= lounge), light (1 / 2), occlusion level (1 / 2 / 3 = the paper's none / low / high, [I]) and
object category (kitchen / food / tools). Written by :mod:`thor2exp.render.scenes`, read by
:mod:`thor2exp.data.uwis`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import ConfigError

__all__ = [
    "UWIS_CLASSES",
    "UWIS_NEVER_EVALUATED",
    "ENVIRONMENTS",
    "LIGHTS",
    "OCCLUSION_LEVELS",
    "OCCLUSION_NAMES",
    "CATEGORIES",
    "UWIS_VIDEO_CELLS",
    "UWIS_VIDEO_TABLE",
    "VideoConditions",
    "decode_video",
    "uwis_video_id",
    "FRAME_SUFFIXES",
    "DATASET_YAML",
    "DATASET_YAML_KEYS",
    "SCENES_FORMAT",
    "SCENES_VERSION",
    "DEPTH_UNITS_PER_M",
    "images_dir",
    "frame_files",
    "frame_id",
]

#: The 17 evaluated classes; class id = index (spec §7, Appendix B).
UWIS_CLASSES = (
    "potted_meat_can", "screw_driver", "padlock", "mug", "tomato_soup", "mustard_bottle", "bowl", "foam_brick",
    "scissors", "bleach_cleanser", "tennis_ball", "spoon", "pitcher_base", "clamp", "plate", "hammer", "gelatin_box",
)
#: Present in the scenes but never evaluated (spec §6.1).
UWIS_NEVER_EVALUATED = ("ice_cream", "hot_sauce", "chips_can")
ENVIRONMENTS = ("warehouse", "lounge")
LIGHTS = (1, 2)
OCCLUSION_LEVELS = (1, 2, 3)
#: Occlusion ("separation") level -> the paper's name [I] (spec §7).
OCCLUSION_NAMES = {1: "none", 2: "low", 3: "high"}
CATEGORIES = ("kitchen", "food", "tools")

#: Spec §7 table: (light, level) -> category -> (warehouse, warehouse, lounge, lounge) video ids. The scene
#: generator writes into exactly these ids, so generated scenes decode like real UW-IS data.
UWIS_VIDEO_CELLS: dict[tuple[int, int], dict[str, tuple[int, int, int, int]]] = {
    (1, 1): {"kitchen": (41, 42, 176, 177), "food": (32, 33, 167, 168), "tools": (50, 51, 185, 186)},
    (1, 2): {"kitchen": (44, 45, 179, 180), "food": (35, 36, 170, 171), "tools": (53, 54, 188, 189)},
    (1, 3): {"kitchen": (46, 48, 182, 183), "food": (38, 39, 173, 174), "tools": (56, 57, 191, 192)},
    (2, 1): {"kitchen": (68, 69, 203, 204), "food": (77, 78, 212, 213), "tools": (59, 60, 194, 195)},
    (2, 2): {"kitchen": (71, 72, 206, 207), "food": (80, 81, 215, 216), "tools": (62, 63, 197, 198)},
    (2, 3): {"kitchen": (74, 75, 209, 210), "food": (83, 84, 218, 219), "tools": (65, 66, 200, 201)},
}

#: The four files of one frame, ``<fid>_<suffix>``; ``poses.yaml`` is the one a writer renames into place last.
FRAME_SUFFIXES = ("rgb.png", "depth.png", "labels.png", "poses.yaml")
#: The optional thor2exp extension file at the dataset root, and the keys it may hold.
DATASET_YAML = "dataset.yaml"
DATASET_YAML_KEYS = ("format", "version", "classes", "ignored_classes", "intrinsics", "depth_units_per_m",
                     "generator", "videos")
#: ``format`` / ``version`` of the ``dataset.yaml`` our scene generator writes (informational for the reader).
SCENES_FORMAT = "thor2exp.scenes"
SCENES_VERSION = 1
#: Depth PNG units per metre of UW-IS (millimetres), the default of ``dataset.yaml``'s ``depth_units_per_m``.
DEPTH_UNITS_PER_M = 1000


@dataclass(frozen=True)
class VideoConditions:
    """Recording conditions of one UW-IS video (spec §7)."""

    video: int
    environment: str
    light: int
    occlusion: int
    category: str

    @property
    def occlusion_name(self) -> str:
        """``none`` / ``low`` / ``high`` (the paper's names for levels 1 / 2 / 3)."""
        return OCCLUSION_NAMES[self.occlusion]

    def tags(self) -> dict[str, Any]:
        return {"video": self.video, "environment": self.environment, "light": self.light,
                "occlusion_level": self.occlusion, "occlusion": self.occlusion_name, "category": self.category}


def _environment_of(video: int) -> str:
    return "warehouse" if video < 167 else "lounge"


def _build_table() -> dict[int, VideoConditions]:
    out: dict[int, VideoConditions] = {}
    for (light, level), cells in UWIS_VIDEO_CELLS.items():
        for category, ids in cells.items():
            for vid in ids:
                out[vid] = VideoConditions(vid, _environment_of(vid), light, level, category)
    return dict(sorted(out.items()))


#: Every evaluated video id (72) -> its conditions.
UWIS_VIDEO_TABLE: dict[int, VideoConditions] = _build_table()


def decode_video(video: int | str) -> VideoConditions:
    """Conditions of UW-IS video ``video`` (an id of the spec §7 table); ConfigError for any other id."""
    try:
        vid = int(video)
    except (TypeError, ValueError):
        raise ConfigError(f"video id {video!r} is not an integer") from None
    if vid not in UWIS_VIDEO_TABLE:
        raise ConfigError(f"video id {vid} is not one of the 72 evaluated UW-IS videos (spec §7 table); "
                          f"valid ids: {sorted(UWIS_VIDEO_TABLE)}")
    return UWIS_VIDEO_TABLE[vid]


def uwis_video_id(environment: str, light: int, level: int, category: str, index: int = 0) -> int:
    """The UW-IS video id (spec §7) of a condition; ``index`` 0 / 1 picks the first / second video of the cell."""
    if environment not in ENVIRONMENTS:
        raise ConfigError(f"environment {environment!r} is not one of {list(ENVIRONMENTS)}")
    if (light, level) not in UWIS_VIDEO_CELLS:
        raise ConfigError(f"light {light!r} / level {level!r}: lights are 1, 2 and levels 1, 2, 3 (spec §7)")
    if category not in CATEGORIES:
        raise ConfigError(f"category {category!r} is not one of {list(CATEGORIES)}")
    if index not in (0, 1):
        raise ConfigError(f"video index {index!r} must be 0 or 1 (UW-IS has two videos per condition)")
    ids = UWIS_VIDEO_CELLS[(light, level)][category]
    return ids[(0 if environment == "warehouse" else 2) + index]


def images_dir(root: str | Path, video: int) -> Path:
    """``<root>/<video>/images``, the folder holding a video's frames."""
    return Path(root) / str(int(video)) / "images"


def frame_files(images: str | Path, fid: str) -> tuple[Path, Path, Path, Path]:
    """(rgb, depth, labels, poses) paths of frame ``fid`` inside a video's ``images`` folder."""
    images = Path(images)
    rgb, depth, labels, poses = (images / f"{fid}_{s}" for s in FRAME_SUFFIXES)
    return rgb, depth, labels, poses


def frame_id(index: int) -> str:
    """The file-name frame id our scene generator gives frame ``index`` of a video (the name up to the first ``_``).

    Real UW-IS frame ids are whatever precedes the first ``_``; readers must not assume this form."""
    return f"{index:06d}"
