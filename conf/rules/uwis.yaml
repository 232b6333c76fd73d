# THOR's RuleCodes for the 17 UW-IS classes (spec §6.6), "obtained using a 20 % threshold on actual object
# dimensions". A prediction of class c is "possible" for an object iff the object's return code is in codes[c].
# Codes: 0 all faces similar; 11 / 21 / 31 two similar, the third smaller; 12 / 22 / 32 two similar, the third
# greater; 4 all different (spec §6.4 step 20).
# variant compat: the table exactly as published (scissors [14]: that code never occurs, so scissors is never
#   "possible"; spec §9.1 item 9, §9.3 item 8). variant corrected: scissors [4] (the probable intent).
name: uwis
variants:
  compat:
    mustard_bottle: [4]
    gelatin_box: [12, 22, 32]
    bleach_cleanser: [4]
    clamp: [4]
    tennis_ball: [12, 22, 32]
    tomato_soup: [11, 21, 31]
    foam_brick: [4]
    pitcher_base: [11, 21, 31, 4]
    mug: [0, 11, 21, 31]
    screw_driver: [11, 21, 31]
    hammer: [4]
    scissors: [14]
    padlock: [4]
    plate: [12, 22, 32]
    bowl: [12, 22, 32]
    potted_meat_can: [12, 22, 32]
    spoon: [4]
  corrected:
    mustard_bottle: [4]
    gelatin_box: [12, 22, 32]
    bleach_cleanser: [4]
    clamp: [4]
    tennis_ball: [12, 22, 32]
    tomato_soup: [11, 21, 31]
    foam_brick: [4]
    pitcher_base: [11, 21, 31, 4]
    mug: [0, 11, 21, 31]
    screw_driver: [11, 21, 31]
    hammer: [4]
    scissors: [4]
    padlock: [4]
    plate: [12, 22, 32]
    bowl: [12, 22, 32]
    potted_meat_can: [12, 22, 32]
    spoon: [4]
