# OCID, YCB10 part (THOR2 Table I). Keys = thor2exp.data.ocid.OCIDReader arguments (docs/datasets.md).
# OCID has no class file: set class_map and/or ocid_ref.
_target_: thor2exp.data.ocid.OCIDReader
root: ???                  # the OCID root holding ARID20/ ARID10/ YCB10/
subsets: [YCB10]
locations: null            # [floor, table]
cameras: null              # [bottom, top] = Table I's lower / upper camera ([I]); lower/upper accepted
groups: null               # YCB10: [cuboid, curved, mixed]
sequences: null            # explicit sequence paths, e.g. [YCB10/table/top/curved/seq13]
classes: null              # null = the 17 UW-IS classes
aliases: null              # null = YCB names -> UW-IS classes (tomato_soup_can -> tomato_soup, ...)
ignored: []
class_map: null            # YAML/JSON {sequence path: {instance id: class name}}
ocid_ref: null             # OCID-Ref JSON file(s) (scene_path, sub_dataset, scene_instance_id, class)
ref_id_offset: 0           # label value = scene_instance_id + ref_id_offset ([I])
points_from: auto          # pcd | depth | auto (pcd when the sequence has one)
intrinsics: null           # null = fx = fy = 570.3422, cx = 319.5, cy = 239.5 (third-party, [I])
fit_intrinsics: false      # fit fx, fy, cx, cy per frame to the organised pcd
depth_units_per_m: 1000.0
swap_rb: false
strict: false
