# sadgs demo scene: a wooden table with 12 objects built from analytic primitives.
# Units are metres, z is up, the table top is z = 0. Colours are linear RGB in [0, 1].
# Hard cases: nesting (egg in bowl on plate), touching/overlapping (the apples overlap, the pencil lies
# on the book, the bowl stands on the plate), similar instances (red/blue mug, red/green apple), and an
# object near the edge (orange) that leaves the view and comes back (it gets a new track id).
scene: tabletop

image: {width: 160, height: 120, fov_x_deg: 55.0, supersample: 2}
orbit: {views: 60, radius: 0.9, look_at: [0.0, 0.0, 0.04], elevation_deg: [32.0, 62.0], elevation_cycles: 2.0, azimuth_start_deg: 180.0, turns: 1.0}
light: {direction: [0.4, -0.3, 1.0], ambient: 0.35, diffuse: 0.75, sky_top: [0.62, 0.74, 0.9], sky_bottom: [0.88, 0.9, 0.93]}
table:
  size: [3.0, 3.0, 0.05]
  texture: {kind: wood, color: [0.6, 0.4, 0.22], color2: [0.42, 0.25, 0.12], period: 0.08, amount: 0.15}
sparse: {points: 4000, min_track: 2}
labels: {min_area_px: 16, scale: 4}

objects:
  - name: plate
    query: plate
    parts:
      - {shape: cone, center: [0.0, 0.0, 0.0], r_bottom: 0.10, r_top: 0.13, height: 0.015,
         texture: {kind: faces, color: [0.82, 0.82, 0.8], top: [0.95, 0.94, 0.9]}}
    phrases: [a white plate, a plate, a ceramic plate, a round dinner plate, the edge of a white plate]
    wrong_attribute: [a black plate, a square plate]

  - name: bowl
    query: bowl
    parts:
      - {shape: bowl, center: [0.0, 0.0, 0.1], radius: 0.085, thickness: 0.008,
         texture: {kind: noise, color: [0.18, 0.55, 0.6], period: 0.01, amount: 0.12}}
    phrases: [a teal bowl, a bowl, a ceramic bowl, a turquoise soup bowl, the rim of a bowl]
    wrong_attribute: [a yellow bowl, a wooden bowl]

  - name: egg
    query: egg
    parts:
      - {shape: ellipsoid, center: [0.0, 0.0, 0.058], radii: [0.026, 0.026, 0.034], rotate: [10.0, 0.0, 0.0],
         texture: {kind: noise, color: [0.93, 0.84, 0.7], period: 0.006, amount: 0.08}}
    phrases: [an egg, a brown egg, a chicken egg, an egg in a bowl, the top of an egg]
    wrong_attribute: [a white egg, a boiled egg, a blue egg]

  - name: red_mug
    query: red mug
    parts:
      - {shape: cylinder, center: [0.21, 0.055, 0.0], radius: 0.04, height: 0.095,
         texture: {kind: faces, color: [0.78, 0.08, 0.08], top: [0.25, 0.14, 0.07]}}
      - {shape: torus, center: [0.25, 0.055, 0.05], rotate: [90.0, 0.0, 0.0], major: 0.028, minor: 0.007,
         texture: {kind: solid, color: [0.78, 0.08, 0.08]}}
    phrases: [a red mug, a red coffee mug, a red cup, a mug of coffee, a red handle]
    wrong_attribute: [a blue mug, a green mug]

  - name: blue_mug
    query: blue mug
    parts:
      - {shape: cylinder, center: [0.21, -0.055, 0.0], radius: 0.04, height: 0.095,
         texture: {kind: faces, color: [0.1, 0.22, 0.75], top: [0.25, 0.14, 0.07]}}
      - {shape: torus, center: [0.25, -0.055, 0.05], rotate: [90.0, 0.0, 0.0], major: 0.028, minor: 0.007,
         texture: {kind: solid, color: [0.1, 0.22, 0.75]}}
    phrases: [a blue mug, a blue coffee mug, a blue cup, a mug of coffee, a blue handle]
    wrong_attribute: [a red mug, a green mug]

  - name: red_apple
    query: red apple
    parts:
      - {shape: sphere, center: [-0.2, 0.06, 0.038], radius: 0.038,
         texture: {kind: noise, color: [0.72, 0.07, 0.06], period: 0.008, amount: 0.15}}
      - {shape: cylinder, center: [-0.2, 0.06, 0.07], radius: 0.003, height: 0.018,
         texture: {kind: solid, color: [0.3, 0.2, 0.08]}}
      - {shape: ellipsoid, center: [-0.19, 0.06, 0.084], radii: [0.013, 0.006, 0.002], rotate: [0.0, -20.0, 0.0],
         texture: {kind: solid, color: [0.15, 0.5, 0.12]}}
    phrases: [a red apple, an apple, a shiny red apple, a red fruit, the red skin of an apple]
    wrong_attribute: [a green apple, a red tomato]

  - name: green_apple
    query: green apple
    parts:
      - {shape: sphere, center: [-0.2, -0.014, 0.038], radius: 0.038,
         texture: {kind: noise, color: [0.42, 0.72, 0.16], period: 0.008, amount: 0.15}}
      - {shape: cylinder, center: [-0.2, -0.014, 0.07], radius: 0.003, height: 0.018,
         texture: {kind: solid, color: [0.3, 0.2, 0.08]}}
    phrases: [a green apple, an apple, a granny smith apple, a green fruit, the green skin of an apple]
    wrong_attribute: [a red apple, a green pear]

  - name: book
    query: book
    parts:
      - {shape: box, center: [-0.02, -0.24, 0.015], size: [0.2, 0.14, 0.03], rotate: [0.0, 0.0, 15.0],
         texture: {kind: faces, color: [0.93, 0.9, 0.8], top: [0.12, 0.18, 0.42], bottom: [0.12, 0.18, 0.42]}}
    phrases: [a book, a navy blue book, a closed book, a hardcover book, the cover of a book]
    wrong_attribute: [a red book, an open book]

  - name: pencil
    query: pencil
    parts:
      - {shape: cylinder, center: [-0.11, -0.2, 0.035], rotate: [0.0, 90.0, -20.0], radius: 0.005, height: 0.15,
         texture: {kind: solid, color: [0.95, 0.75, 0.1]}}
      - {shape: cone, center: [0.031, -0.2513, 0.035], rotate: [0.0, 90.0, -20.0], r_bottom: 0.005, r_top: 0.0, height: 0.02,
         texture: {kind: solid, color: [0.85, 0.68, 0.48]}}
    phrases: [a pencil, a yellow pencil, a wooden pencil, a sharpened pencil, the tip of a pencil]
    wrong_attribute: [a red pencil, a pen]

  - name: cube
    query: rubik's cube
    parts:
      - {shape: box, center: [0.07, 0.21, 0.0275], size: [0.055, 0.055, 0.055], rotate: [0.0, 0.0, 25.0],
         texture: {kind: cube, colors: [[0.8, 0.1, 0.1], [0.95, 0.5, 0.05], [0.1, 0.6, 0.2], [0.1, 0.25, 0.8], [0.95, 0.95, 0.95], [0.95, 0.85, 0.1]]}}
    phrases: ["a rubik's cube", a puzzle cube, a colorful cube, a toy cube, a cube with colored squares]
    wrong_attribute: [a wooden block, a dice]

  - name: bottle
    query: green bottle
    parts:
      - {shape: cylinder, center: [-0.12, 0.24, 0.0], radius: 0.03, height: 0.13,
         texture: {kind: noise, color: [0.08, 0.42, 0.18], period: 0.02, amount: 0.1}}
      - {shape: cone, center: [-0.12, 0.24, 0.13], r_bottom: 0.03, r_top: 0.012, height: 0.04,
         texture: {kind: solid, color: [0.08, 0.42, 0.18]}}
      - {shape: cylinder, center: [-0.12, 0.24, 0.17], radius: 0.012, height: 0.03,
         texture: {kind: faces, color: [0.08, 0.42, 0.18], top: [0.75, 0.7, 0.3]}}
    phrases: [a green bottle, a glass bottle, a bottle, a wine bottle, the neck of a green bottle]
    wrong_attribute: [a brown bottle, a green vase]

  - name: orange
    query: orange
    parts:
      - {shape: sphere, center: [0.40, 0.20, 0.035], radius: 0.035,
         texture: {kind: noise, color: [0.95, 0.5, 0.05], period: 0.004, amount: 0.12}}
    phrases: [an orange, an orange fruit, a round orange, a citrus fruit, a tangerine]
    wrong_attribute: [a lemon, a grapefruit]

tracker:
  min_instance_px: 1
  leakage: {enabled: true, frame_fraction: 0.30, grow_px: [2, 5]}
  id_switch: {enabled: true, pairs: [[red_mug, blue_mug], [red_apple, green_apple]], run_fraction: 0.15}
  reentry: {enabled: true, object: orange}
  missed: {enabled: true, rate: 0.05}
  spurious: {enabled: true, blobs_per_frame: 0.5, radius_px: [2, 4]}
  # the failure modes below are off in the demo scene; `sadgs bench synthetic --failures` switches them on one at a time
  bleeding: {enabled: false, frame_fraction: 0.5, band_px: [2, 6], min_depth_step: 0.02}
  inconsistency: {enabled: false, frame_fraction: 0.3, part_fraction: [0.2, 0.5]}
  merge: {enabled: false, frame_fraction: 0.3}
  split: {enabled: false, frame_fraction: 0.3, part_fraction: [0.3, 0.5]}

descriptions:
  views_per_track: 8
  outlier_rate: 0.20
  outlier_kinds: [neighbour, background, wrong_attribute]
  background_words: [a wooden table, a table, the background, a tabletop, wood grain]
