# sadgs scene spec "garden": a picnic on grass with 9 objects in a ring, seen from high above; unlike the
# tabletop's (wooden table, dishes, cluster in the middle). Similar pairs: the yellow and the orange ball,
# the pink and the purple flower pot, the lemon and the lime. The watering can stands far out and leaves
# the view and comes back (it gets a new track id).
scene: garden

image: {width: 160, height: 120, fov_x_deg: 50.0, supersample: 2}
orbit: {views: 60, radius: 1.1, look_at: [0.0, 0.0, 0.05], elevation_deg: [45.0, 70.0], elevation_cycles: 2.5, azimuth_start_deg: 0.0, turns: 1.0}
light: {direction: [0.2, 0.6, 1.0], ambient: 0.3, diffuse: 0.8, sky_top: [0.5, 0.7, 0.95], sky_bottom: [0.85, 0.9, 0.95]}
table:
  size: [4.0, 4.0, 0.05]
  texture: {kind: noise, color: [0.25, 0.48, 0.18], period: 0.015, amount: 0.25}
sparse: {points: 4000, min_track: 2}
labels: {min_area_px: 16, scale: 4}

objects:
  - name: yellow_ball
    query: yellow ball
    parts:
      - {shape: sphere, center: [0.22, 0.0, 0.05], radius: 0.05,
         texture: {kind: stripes, color: [0.95, 0.85, 0.1], color2: [0.85, 0.75, 0.08], period: 0.03, axis: 2}}
    phrases: [a yellow ball, a ball, a yellow rubber ball, a round yellow toy, a yellow beach ball]
    wrong_attribute: [an orange ball, a yellow balloon]

  - name: orange_ball
    query: orange ball
    parts:
      - {shape: sphere, center: [0.16, 0.14, 0.05], radius: 0.05,
         texture: {kind: stripes, color: [0.95, 0.45, 0.05], color2: [0.85, 0.38, 0.04], period: 0.03, axis: 2}}
    phrases: [an orange ball, a ball, an orange rubber ball, a round orange toy, an orange beach ball]
    wrong_attribute: [a yellow ball, an orange balloon]

  - name: pink_pot
    query: pink flower pot
    parts:
      - {shape: cone, center: [-0.05, 0.24, 0.0], r_bottom: 0.04, r_top: 0.055, height: 0.08,
         texture: {kind: faces, color: [0.9, 0.45, 0.6], top: [0.3, 0.2, 0.1]}}
    phrases: [a pink flower pot, a pink pot, a pink planter, a flower pot, a pink ceramic pot]
    wrong_attribute: [a purple flower pot, a pink cup]

  - name: purple_pot
    query: purple flower pot
    parts:
      - {shape: cone, center: [-0.17, 0.16, 0.0], r_bottom: 0.04, r_top: 0.055, height: 0.08,
         texture: {kind: faces, color: [0.45, 0.2, 0.65], top: [0.3, 0.2, 0.1]}}
    phrases: [a purple flower pot, a purple pot, a purple planter, a flower pot, a violet ceramic pot]
    wrong_attribute: [a pink flower pot, a purple cup]

  - name: lemon
    query: lemon
    parts:
      - {shape: ellipsoid, center: [-0.22, -0.04, 0.025], radii: [0.035, 0.025, 0.025],
         texture: {kind: noise, color: [0.95, 0.88, 0.2], period: 0.004, amount: 0.1}}
    phrases: [a lemon, a yellow lemon, a citrus fruit, a ripe lemon, a yellow fruit]
    wrong_attribute: [a lime, a yellow pear]

  - name: lime
    query: lime
    parts:
      - {shape: ellipsoid, center: [-0.16, -0.11, 0.023], radii: [0.03, 0.023, 0.023],
         texture: {kind: noise, color: [0.35, 0.7, 0.15], period: 0.004, amount: 0.1}}
    phrases: [a lime, a green lime, a citrus fruit, a small lime, a green fruit]
    wrong_attribute: [a lemon, a green apple]

  - name: blanket
    query: picnic blanket
    parts:
      - {shape: box, center: [0.02, -0.2, 0.003], size: [0.3, 0.2, 0.006], rotate: [0.0, 0.0, 10.0],
         texture: {kind: stripes, color: [0.85, 0.15, 0.15], color2: [0.95, 0.95, 0.95], period: 0.04, axis: 0}}
    phrases: [a picnic blanket, a red and white blanket, a checkered blanket, a striped cloth, a blanket on the grass]
    wrong_attribute: [a blue blanket, a towel]

  - name: basket
    query: basket
    parts:
      - {shape: box, center: [0.05, -0.2, 0.046], size: [0.12, 0.09, 0.08], rotate: [0.0, 0.0, 10.0],
         texture: {kind: noise, color: [0.65, 0.48, 0.25], period: 0.005, amount: 0.3}}
      - {shape: torus, center: [0.05, -0.2, 0.086], rotate: [90.0, 0.0, 10.0], major: 0.04, minor: 0.005,
         texture: {kind: solid, color: [0.55, 0.4, 0.2]}}
    phrases: [a basket, a wicker basket, a picnic basket, a brown basket, the handle of a basket]
    wrong_attribute: [a cardboard box, a plastic crate]

  - name: watering_can
    query: watering can
    parts:
      - {shape: cylinder, center: [0.52, -0.3, 0.0], radius: 0.05, height: 0.1,
         texture: {kind: faces, color: [0.2, 0.55, 0.45], top: [0.15, 0.4, 0.35]}}
      - {shape: cylinder, center: [0.52, -0.3, 0.05], rotate: [0.0, 60.0, 0.0], radius: 0.008, height: 0.11,
         texture: {kind: solid, color: [0.2, 0.55, 0.45]}}
    phrases: [a watering can, a green watering can, a garden watering can, a metal watering can, the spout of a watering can]
    wrong_attribute: [a bucket, a kettle]

tracker:
  min_instance_px: 1
  leakage: {enabled: true, frame_fraction: 0.30, grow_px: [2, 5]}
  id_switch: {enabled: true, pairs: [[yellow_ball, orange_ball], [pink_pot, purple_pot], [lemon, lime]], run_fraction: 0.15}
  reentry: {enabled: true, object: watering_can}
  missed: {enabled: true, rate: 0.05}
  spurious: {enabled: true, blobs_per_frame: 0.5, radius_px: [2, 4]}

descriptions:
  views_per_track: 8
  outlier_rate: 0.20
  outlier_kinds: [neighbour, background, wrong_attribute]
  background_words: [grass, a lawn, the background, the ground, a garden]
