# UW-IS Occluded (real data), spec §6.1 / §7. Keys = thor2exp.data.uwis.UWISReader arguments (docs/datasets.md).
_target_: thor2exp.data.uwis.UWISReader
root: ???                  # the folder holding <video_id>/images/ (after reorganizeUWISOccluded.sh)
environments: null         # [warehouse, lounge] or a subset; null = all
lights: null               # [1, 2]
occlusions: null           # [1, 2, 3] = none / low / high (names and level1..3 accepted)
categories: null           # [kitchen, food, tools]
videos: null               # explicit video ids of the §7 table, intersected with the filters
classes: null              # null = the 17 UW-IS classes (spec Appendix B)
aliases: {}                # dataset name -> model class
ignored: null              # null = [ice_cream, hot_sauce, chips_can] (present, never evaluated)
intrinsics: null           # null = the UW-IS camera (1280 x 720, fx 920.46, ...)
depth_units_per_m: null    # null = 1000 (depth PNGs in millimetres)
require_all: false         # true: every selected video must be present
strict: false              # true: corrupt frames / empty masks / unknown classes raise instead of being counted
decode_threads: 2          # 2: the colour PNG decodes on a second thread during the rest of the frame; 1: one thread
