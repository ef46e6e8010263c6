# sadgs scene spec "desk": an office desk on a grey-blue cloth with 10 objects, unlike the tabletop's dishes
# and fruit. Similar pairs: the red and the blue marker (same shape, lying side by side), the yellow and the
# green sticky-note pads, the black and the white cup. The stapler sits near the edge, leaves the view and
# comes back (it gets a new track id). The orbit is lower and closer than the tabletop's.
scene: desk

image: {width: 160, height: 120, fov_x_deg: 60.0, supersample: 2}
orbit: {views: 60, radius: 0.8, look_at: [0.0, 0.0, 0.03], elevation_deg: [25.0, 55.0], elevation_cycles: 1.5, azimuth_start_deg: 90.0, turns: 1.0}
light: {direction: [-0.3, 0.5, 1.0], ambient: 0.4, diffuse: 0.7, sky_top: [0.8, 0.8, 0.78], sky_bottom: [0.93, 0.92, 0.9]}
table:
  size: [3.0, 3.0, 0.05]
  texture: {kind: stripes, color: [0.36, 0.42, 0.5], color2: [0.3, 0.35, 0.43], period: 0.05, axis: 0}
sparse: {points: 4000, min_track: 2}
labels: {min_area_px: 16, scale: 4}

objects:
  - name: laptop
    query: laptop
    parts:
      - {shape: box, center: [-0.05, 0.12, 0.008], size: [0.26, 0.18, 0.016], rotate: [0.0, 0.0, -10.0],
         texture: {kind: faces, color: [0.55, 0.56, 0.58], top: [0.2, 0.2, 0.22]}}
      - {shape: box, center: [-0.035, 0.215, 0.09], size: [0.26, 0.012, 0.17], rotate: [-15.0, 0.0, -10.0],
         texture: {kind: faces, color: [0.55, 0.56, 0.58], top: [0.55, 0.56, 0.58]}}
    phrases: [a laptop, a silver laptop, an open laptop, a notebook computer, the keyboard of a laptop]
    wrong_attribute: [a black laptop, a closed laptop]

  - name: red_marker
    query: red marker
    parts:
      - {shape: cylinder, center: [0.16, -0.06, 0.009], rotate: [0.0, 90.0, 5.0], radius: 0.009, height: 0.13,
         texture: {kind: faces, color: [0.8, 0.1, 0.1], top: [0.95, 0.95, 0.95]}}
    phrases: [a red marker, a red pen, a red felt-tip marker, a marker, a red highlighter]
    wrong_attribute: [a blue marker, a red pencil]

  - name: blue_marker
    query: blue marker
    parts:
      - {shape: cylinder, center: [0.16, -0.1, 0.009], rotate: [0.0, 90.0, -5.0], radius: 0.009, height: 0.13,
         texture: {kind: faces, color: [0.1, 0.2, 0.8], top: [0.95, 0.95, 0.95]}}
    phrases: [a blue marker, a blue pen, a blue felt-tip marker, a marker, a blue highlighter]
    wrong_attribute: [a red marker, a blue pencil]

  - name: yellow_notes
    query: yellow sticky notes
    parts:
      - {shape: box, center: [-0.2, -0.1, 0.01], size: [0.07, 0.07, 0.02], rotate: [0.0, 0.0, 20.0],
         texture: {kind: faces, color: [0.9, 0.85, 0.55], top: [0.98, 0.9, 0.2]}}
    phrases: [yellow sticky notes, a pad of yellow notes, a yellow post-it pad, sticky notes, a square yellow pad]
    wrong_attribute: [green sticky notes, a yellow book]

  - name: green_notes
    query: green sticky notes
    parts:
      - {shape: box, center: [-0.1, -0.14, 0.01], size: [0.07, 0.07, 0.02], rotate: [0.0, 0.0, -10.0],
         texture: {kind: faces, color: [0.6, 0.8, 0.55], top: [0.35, 0.85, 0.3]}}
    phrases: [green sticky notes, a pad of green notes, a green post-it pad, sticky notes, a square green pad]
    wrong_attribute: [yellow sticky notes, a green book]

  - name: black_cup
    query: black cup
    parts:
      - {shape: cone, center: [0.2, 0.1, 0.0], r_bottom: 0.03, r_top: 0.04, height: 0.09,
         texture: {kind: faces, color: [0.08, 0.08, 0.09], top: [0.3, 0.18, 0.1]}}
    phrases: [a black cup, a black coffee cup, a dark tumbler, a cup of coffee, a black paper cup]
    wrong_attribute: [a white cup, a black vase]

  - name: white_cup
    query: white cup
    parts:
      - {shape: cone, center: [0.28, 0.02, 0.0], r_bottom: 0.03, r_top: 0.04, height: 0.09,
         texture: {kind: faces, color: [0.92, 0.92, 0.9], top: [0.3, 0.18, 0.1]}}
    phrases: [a white cup, a white coffee cup, a white paper cup, a cup of coffee, a plain white cup]
    wrong_attribute: [a black cup, a white vase]

  - name: phone
    query: phone
    parts:
      - {shape: box, center: [0.0, -0.17, 0.005], size: [0.075, 0.15, 0.01], rotate: [0.0, 0.0, 70.0],
         texture: {kind: faces, color: [0.15, 0.15, 0.17], top: [0.05, 0.06, 0.12]}}
    phrases: [a phone, a smartphone, a black mobile phone, a cell phone, the screen of a phone]
    wrong_attribute: [a white phone, a calculator]

  - name: plant
    query: potted plant
    parts:
      - {shape: cone, center: [-0.28, 0.08, 0.0], r_bottom: 0.035, r_top: 0.05, height: 0.07,
         texture: {kind: noise, color: [0.7, 0.35, 0.2], period: 0.01, amount: 0.1}}
      - {shape: ellipsoid, center: [-0.28, 0.08, 0.11], radii: [0.06, 0.06, 0.05],
         texture: {kind: noise, color: [0.15, 0.5, 0.15], period: 0.006, amount: 0.3}}
    phrases: [a potted plant, a small plant, a green houseplant, a plant in a pot, a terracotta pot]
    wrong_attribute: [a cactus, a flower vase]

  - name: stapler
    query: stapler
    parts:
      - {shape: box, center: [0.36, -0.28, 0.02], size: [0.14, 0.04, 0.04], rotate: [0.0, 0.0, 35.0],
         texture: {kind: faces, color: [0.2, 0.2, 0.2], top: [0.75, 0.1, 0.12]}}
    phrases: [a stapler, a red stapler, an office stapler, a desk stapler, the top of a stapler]
    wrong_attribute: [a hole punch, a tape dispenser]

tracker:
  min_instance_px: 1
  leakage: {enabled: true, frame_fraction: 0.30, grow_px: [2, 5]}
  id_switch: {enabled: true, pairs: [[red_marker, blue_marker], [yellow_notes, green_notes], [black_cup, white_cup]], run_fraction: 0.15}
  reentry: {enabled: true, object: stapler}
  missed: {enabled: true, rate: 0.05}
  spurious: {enabled: true, blobs_per_frame: 0.5, radius_px: [2, 4]}

descriptions:
  views_per_track: 8
  outlier_rate: 0.20
  outlier_kinds: [neighbour, background, wrong_attribute]
  background_words: [a desk, a grey cloth, the background, a tablecloth, a desk mat]
