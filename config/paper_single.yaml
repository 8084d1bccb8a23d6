# Single-target case of the paper (Freundlich, Mordohai, Zavlanos).
# The outer ring R = 36 m is at the sensing limit: f*b/R ~= 1 px = min_disparity_px.
# Reference: activeloc_ros/mission/model.py (the schema) and docs/config_schema.md.
name: paper_single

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
  rho: 5.0e-3                          # default; the paper's Fig. 1 sweeps rho_sweep
  gamma_local: 0.9
  gamma_global: 0.9999
  rho_sweep: [5.0e-2, 5.0e-3, 5.0e-4]
  max_misses: 60

robot:
  start: [36.0, 0.0]                   # outer ring, bearing 0
  start_yaw: 3.141592653589793         # pi: facing the target
  max_speed_mps: 2.0

targets:
  - name: target0
    prior_mean: [0.0, 0.0]
    prior_cov: [[100.0, 0.0], [0.0, 100.0]]
    # Drawn with activeloc_ros.mission.scenarios.draw_true_positions(means, covs, seed=1):
    # z ~ N(0, I) from numpy.random.default_rng(1), redrawn while |z| > 1.5, x = mean + 10 z,
    # rounded to 6 decimals. Mahalanobis distance 0.891.
    true_position: [3.455842, 8.216181]
