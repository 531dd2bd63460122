# fieldloc default configuration: every parameter, its default. A file passed with --config overrides any subset.
preprocess:
  min_range: 1.5          # m, scan points closer than this are dropped (the vehicle itself)
  max_range: 80.0         # m, scan points farther than this are dropped
  max_points: 500000      # a scan with more points (after cleaning) is rejected as SCAN_TOO_LARGE
map:
  voxel: 0.2              # m, voxel size of a map merged from scans
  every: 2                # map build uses every N-th scan of a dataset
  offset: 0               # ... starting at this scan
field:
  levels:                 # coarse to fine; the matcher runs LM at each in turn
    - {resolution: 2.0, sigma_hit: 2.0}   # m grid spacing, m sigma_hit of the endpoint model
    - {resolution: 1.0, sigma_hit: 1.0}
    - {resolution: 0.5, sigma_hit: 0.5}
    - {resolution: 0.2, sigma_hit: 0.2}
  truncation_sigmas: 5.0  # distances saturate at this many sigma_hit (the model is flat there: z_rand dominates)
  block: 8                # grid nodes per block edge; only blocks within the truncation of a map point are stored
model:
  z_hit: 0.9              # weight of the hit (Gaussian) term of the endpoint model
  z_rand: 0.1             # weight of the uniform random-measurement term
  z_max: 80.0             # m, maximum range: readings at or beyond it are skipped; z_rand / z_max is its density
matcher:
  query_voxel: 1.0        # m, the scan is voxel-downsampled to this before matching
  max_iterations: 30      # LM iterations per level at most
  lambda_init: 0.001      # initial LM damping (Marquardt, relative to diag H)
  min_step: 0.0005        # converged when every tangent component of a step is below this (rad, m)
  inlier_sigmas: 3.0      # a point within this many sigma_hit of the map counts as an inlier
  covariance_inflation: 6.5  # match covariance = inv(H) * this; measured: P2 NEES mean 39 at 1.0, 6 (= dof) at 6.5
  count_weight_power: 0.5    # a query centroid weighs (raw points in its voxel) ** this; 0 = all equal, 1 = every beam
  coarse_spacing: 0.25       # m; a level of resolution r uses every (r / this)-th query point (all at the finest)
odometry:
  voxel_size: 0.8         # m, KISS-ICP voxel size (its own default for 80 m; 0.5 and 1.0 lose a turn on 3.4 m steps)
  max_range: 80.0         # m, KISS-ICP range crop
  min_range: 1.5          # m
localizer:
  lost_inlier_fraction: 0.3   # state LOST when fewer query points than this fraction are inliers
