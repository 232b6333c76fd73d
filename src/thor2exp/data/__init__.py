"""Dataset readers (synthetic view library, UW-IS Occluded / generated scenes, OCID, YCB real images), the
descriptor cache and the Lightning DataModules.

Readers (docs/datasets.md): every reader verifies its tree on construction, iterates frames lazily in a sorted
deterministic order and counts per-object problems in a :class:`~thor2exp.errors.SkipCounter`.
"""

# --- readers (area `readers`) ---------------------------------------------------------------------------------
from .frames import READER_TARGETS, ClassMap, Frame, FrameDecodeError, FrameReader, build_reader, record_skips
from .ocid import CAMERA_NAMES, OCIDReader, fit_intrinsics, load_class_map, parse_ocid_ref
from .pcd import read_organized_points, read_pcd, write_pcd
from .synthetic import LibraryObject, SyntheticLibrary, SyntheticView
from .uwis import (UWIS_CLASSES, UWIS_NEVER_EVALUATED, UWIS_VIDEO_TABLE, UWISReader, VideoConditions, decode_video,
                   select_videos)
from .viewsets import TRAINING_FLIPS, VIEW_SET_NAMES, ViewSet, in_view_set, sample_keys, view_set
from .ycb import YCB_TO_UWIS_ALIASES, YCBRealReader, select_fraction
# --- end readers ----------------------------------------------------------------------------------------------

# --- descriptor cache, training library, DataModules (area `cache`) -------------------------------------------
from ..cache import (CacheEntry, CacheStage, CacheWarning, ChunkedArray, KeyInputs, PrepareReport, UnitResult,
                    open_entry, parse_shard, prepare)
from .library import SplitParams, layer_features, library_rows, split_library
from .stages import FrameDescriptorStage, SyntheticDescriptorStage

_LAZY_DATAMODULES = ("SyntheticLibraryDataModule", "EvalDataModule", "EvalRecord", "ExcludedObject",
                     "make_dataloader")


def __getattr__(name: str):
    # The DataModules import Lightning (seconds): load them on first use, so that cache worker processes and
    # the readers stay light.
    if name in _LAZY_DATAMODULES:
        from . import datamodules

        return getattr(datamodules, name)
    raise AttributeError(f"module 'thor2exp.data' has no attribute {name!r}")
# --- end cache ------------------------------------------------------------------------------------------------
