# The scenes of a dataset: build them with `d2p-data ingest SOURCE --manifest scene_manifest.yaml
# --scene NAME` (scene options and category presets are taken from here).
# Keys are checked strictly: an unknown key, a wrong type or a missing file is an error with its line.
version: 1

# Category presets on top of the built-in ones (statues: SIFT + exhaustive brute-force matching;
# vegetation: ALIKED + LightGlue, exhaustive up to 30 frames, else each frame with its next 10).
# Any stage option may be set here.
categories:
  statues:
    sfm: {feature_backend: sift, matching: exhaustive}
  vegetation:
    sfm: {feature_backend: aliked_lightglue, matching: auto, exhaustive_max_images: 30}
    gate: {max_observation_error: 2.0}

scenes:
  - name: orbit
    category: statues
    source: examples/orbit/orbit.mp4
    device: synthetic renderer (d2p_data.synthetic, examples/make_orbit.py)
    licence: MIT (rendered by this project)
    ground_truth: examples/orbit/orbit_gt.json
    anonymise: false  # rendered scene: there are no people in it
    options:
      frames: {fps: 1.0}
