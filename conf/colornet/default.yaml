# Mapper colour network (THOR2 §III-A; spec §8.1, A1-A9). Keys = thor2exp.color.ColorNetworkParams fields.
grid_levels: 32            # sRGB levels per channel of the clustering sub-grid (A1; ablate 16 / 64)
eps: null                  # DBSCAN radius in HyAB units; null = eps_factor x the grid's largest 1-NN spacing (A5)
eps_factor: 1.1            # A5: keeps each cube's slice of the gamut connected (n=32 -> eps ~ 6.06)
min_samples: 3             # DBSCAN min_samples incl. the point itself (Kepler-Mapper's default)
n_cubes: [3, 8]            # intervals of the (chroma, hue) lens (THOR2)
perc_overlap: [0.10, 0.25] # gains g1, g2 (THOR2)
xi: 0.39269908169872414    # hue offset = pi/8 (THOR2)
hue_mode: atan2            # atan2 (spec A3) | arctan (the paper's literal xi + arctan(b/a))
redundant: duplicates      # none | duplicates (kmapper remove_duplicate_nodes, A6) | subsets (also strict subsets)
cyclic_edges: true         # A7: edges between the first and last hue intervals
extend_rule: core          # A8 border rule for non-grid colours: core (DBSCAN's) | clustered (any clustered colour)
