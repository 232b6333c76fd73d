# Lighting palettes of the two environments: UW-IS light 1 and light 2 (-> EnvironmentParams.light1 / light2).
# azimuth / elevation: direction *towards* the light (world frame: azimuth 0 = +x, 90 = the wall side, -90 = the camera
# side, elevation 90 = overhead). Each video perturbs its light within +- the jitters (seeded, recorded in dataset.yaml).
warehouse:
  light1: {azimuth_deg: -60.0, elevation_deg: 75.0, intensity: 0.7, ambient: 0.35, colour_temperature_k: 5200.0,
           direction_jitter_deg: 10.0, intensity_jitter: 0.1, temperature_jitter_k: 300.0}   # overhead fluorescent
  light2: {azimuth_deg: 200.0, elevation_deg: 35.0, intensity: 0.9, ambient: 0.2, colour_temperature_k: 4000.0,
           direction_jitter_deg: 10.0, intensity_jitter: 0.1, temperature_jitter_k: 300.0}   # low work lamp
lounge:
  light1: {azimuth_deg: -140.0, elevation_deg: 45.0, intensity: 0.8, ambient: 0.3, colour_temperature_k: 2900.0,
           direction_jitter_deg: 10.0, intensity_jitter: 0.1, temperature_jitter_k: 300.0}   # warm lamp, front left
  light2: {azimuth_deg: -30.0, elevation_deg: 25.0, intensity: 1.0, ambient: 0.25, colour_temperature_k: 6500.0,
           direction_jitter_deg: 10.0, intensity_jitter: 0.1, temperature_jitter_k: 300.0}  # daylight, window front right
