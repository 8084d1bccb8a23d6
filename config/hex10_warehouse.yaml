# hex10 (ten targets on a hexagonal lattice, 100 m apart; see hex10.yaml) in a warehouse:
# racks of shelf rows at t1, t0, t8 (rows along y) and t2 (rows along x), and a loading bay
# around t9 open to +x (config/maps/hex10_warehouse.yaml, written by
# tools/make_warehouse_map.py). Views inside a shelf or without a line of sight to the
# target are not taken; the robot drives around the rows. Same priors and true positions as
# hex10, so the two presets compare the planners with and without obstacles.
# Reference: activeloc_ros/mission/model.py (the schema) and docs/config_schema.md.
name: hex10_warehouse

sensor:
  image_width_px: 1024.0
  fov_deg: 70.0
  baseline_m: 0.05
  pixel_sigma_px: 1.0
  min_disparity_px: 1.0

grid:
  radius_m: 36.0
  rings: 10
  bearings: 10

covariance_space:
  n_lambda: 10
  n_alpha: 10
  n_theta: 15
  kappa_lambda: 15.0
  kappa_alpha: 12.0

planner:
  rho: 5.0e-4
  gamma_local: 0.9
  gamma_global: 0.9999
  rho_sweep: []
  max_misses: 60

robot:
  start: [-50.0, 0.0]                  # 50 m outside the lattice on the -x side
  start_yaw: 0.0                       # facing +x, towards the lattice
  max_speed_mps: 2.0

# Priors: 100 I m^2 (sigma = 10 m). True positions drawn with
# activeloc_ros.mission.scenarios.draw_true_positions(means, covs, seed=0): for t0..t9 in order,
# z ~ N(0, I) from numpy.random.default_rng(0), redrawn while |z| > 1.5, x = mean + 10 z,
# rounded to 6 decimals. The comment after each is its Mahalanobis distance from the prior.
map:
  file: maps/hex10_warehouse.yaml      # map_server's format, relative to this file
  robot_radius_m: 0.5
  allow_unknown: false

targets:
  - name: t0
    prior_mean: [200.0, 0.0]
    prior_cov: [[100.0, 0.0], [0.0, 100.0]]
    true_position: [201.257302, -1.321049]      # 0.182
  - name: t1
    prior_mean: [100.0, 0.0]
    prior_cov: [[100.0, 0.0], [0.0, 100.0]]
    true_position: [106.404227, 1.049001]       # 0.649
  - name: t2
    prior_mean: [150.0, 86.602540]
    prior_cov: [[100.0, 0.0], [0.0, 100.0]]
    true_position: [144.643306, 90.218491]      # 0.646
  - name: t3
    prior_mean: [150.0, -86.602540]
    prior_cov: [[100.0, 0.0], [0.0, 100.0]]
    true_position: [142.962648, -99.256755]     # 1.448
  - name: t4
    prior_mean: [250.0, 86.602540]
    prior_cov: [[100.0, 0.0], [0.0, 100.0]]
    true_position: [243.767255, 87.0158]        # 0.625
  - name: t5
    prior_mean: [50.0, 86.602540]
    prior_cov: [[100.0, 0.0], [0.0, 100.0]]
    true_position: [37.540891, 79.279866]       # 1.445
  - name: t6
    prior_mean: [50.0, -86.602540]
    prior_cov: [[100.0, 0.0], [0.0, 100.0]]
    true_position: [44.55741, -89.765542]       # 0.629
  - name: t7
    prior_mean: [250.0, -86.602540]
    prior_cov: [[100.0, 0.0], [0.0, 100.0]]
    true_position: [254.116305, -76.177406]     # 1.121
  - name: t8
    prior_mean: [300.0, 0.0]
    prior_cov: [[100.0, 0.0], [0.0, 100.0]]
    true_position: [298.714653, 13.664635]      # 1.372
  - name: t9
    prior_mean: [0.0, 0.0]
    prior_cov: [[100.0, 0.0], [0.0, 100.0]]
    true_position: [-6.651947, 3.515101]        # 0.752
