# Our generated cluttered scenes (thor2-render job=scenes): the UW-IS layout + dataset.yaml (docs/FORMATS.md).
# Classes and intrinsics come from <root>/dataset.yaml when these keys are null.
_target_: thor2exp.data.uwis.UWISReader
root: ???
environments: null
lights: null
occlusions: null
categories: null
videos: null
classes: null
aliases: {}
ignored: null
intrinsics: null
depth_units_per_m: null
require_all: false
strict: false
decode_threads: 2
