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
    - {resolution: 2.0, sigma_hit: 2.0}   # m grid spacing, m sigma_hit of the endpoint model; distance to the nearest map point (smooth: the basin)
    - {resolution: 1.0, sigma_hit: 1.0}
    - {resolution: 0.5, sigma_hit: 0.5}
    - {resolution: 0.2, sigma_hit: 0.05, surface: true}  # surface: each node names its nearest surface; the distance to it is measured at the point (exact on planes, lines, points)
  truncation_sigmas: 5.0  # distances saturate at this many sigma_hit (the model is flat there: z_rand dominates), where a level gives no truncation
  block: 8                # grid nodes per block edge; only blocks within the truncation of a map point are stored
  surface_cell: 0.3       # m, a map point's local shape (plane, line or point) from the points in the 3x3x3 cells of this edge around it
  surface_flatness: 0.3   # a plane is thinner (a line narrower) than this ratio of sigmas across / along it
  surface_radius: 0.4     # m, a map point stands for a disc (a segment) of this radius of its plane (line)
model:
  z_hit: 0.9              # weight of the hit (Gaussian) term of the endpoint model
  z_rand: 0.1             # weight of the uniform random-measurement term
  z_max: 80.0             # m, maximum range: readings at or beyond it are skipped; z_rand / z_max is its density
  by_angle: []            # per angle of incidence, [{up_to_deg, sigma_hit, z_hit, z_rand}] from `fieldloc calibrate sensor --by-angle`: the finest level weighs a point by (sigma_hit / its bin's)^2; [] off
beam:                     # the beam-based sensor model (matching/beam.py); weights z_hit + z_short + z_max + z_rand = 1
  z_hit: 0.7              # weight of the hit term: a Gaussian around the ray-cast expected range
  z_short: 0.1            # weight of the short term: an exponential over [0, expected range] (unexpected objects)
  z_max: 0.1              # weight of the max-range term: a point mass at max_range (a reading at or beyond it)
  z_rand: 0.1             # weight of the random term: uniform 1 / max_range over [0, max_range)
  sigma_hit: 0.2          # m, standard deviation of the hit term
  lambda_short: 0.1       # 1/m, rate of the short term's exponential
  max_range: 80.0         # m, the sensor's maximum range (the book's z_max); a beam that hits nothing expects it
  hit_threshold: 0.05     # m, ray casting: a beam hits the map where the finest level's distance falls below this (KITTI held-out log-likelihood per beam: -2.05 at 0.05, -2.44 at 0.1)
  by_angle: []            # per angle of incidence, [{up_to_deg, z_hit, z_short, z_max, z_rand, sigma_hit, lambda_short}] (calibrate sensor --by-angle); [] off
matcher:
  query_voxel: 1.0        # m, the scan is voxel-downsampled to this before matching
  query_point: surface    # a voxel's point: its centroid where its points are planar (noise averaged, on the plane), else the point nearest it; nearest; centroid
  max_iterations: 30      # LM iterations per level (per round on a surface level) at most
  lambda_init: 1.0        # initial LM damping (Marquardt, relative to diag H)
  min_step: 0.0005        # converged when every tangent component of a step is below this (rad, m; a coarse level: times the square of its resolution over the finest's)
  inlier_sigmas: 3.0      # a point within this many report_sigma of the map counts as an inlier
  report_sigma: 0.15      # m, a match reports its score (per-point log-likelihood) and inliers with the endpoint model at this sigma_hit, on the finest level's distances: the recovery section's thresholds are in these terms
  residual_correlation_m: 10.0 # m, residuals of query points closer than this count as correlated (the match covariance; the scale saturates by 10: sim 12.4 at 10, 12.3 at 20)
  correlation_cell: 2.0      # m, ... pairs within one cube of this edge summed exactly, pairs of cubes by the cubes' sums
  count_weight_power: 0.5    # a query point weighs (raw points in its voxel) ** this; 0 = all equal, 1 = every beam
  coarse_spacing: 0.25       # m; a level of resolution r uses every (r / this)-th query point (all at the finest)
  point_weight: 0.0          # a surface level's weight on a residual to a map point with no plane or line (foliage, a sparse map's lone points)
  thickness: 0.0125          # m; a residual to a surface weighs thickness^2 / (thickness^2 + its spread), the spread the variance of the surface's map points across it (a kerb or a corner mixed into a plane); 0: off
  edge_weight: 0.3           # a query point whose voxel's points are not planar (an edge, a corner, foliage) weighs this much
  rounds: 4                  # a surface level associates each point with its surface, runs LM with those held, and repeats: this many rounds
  early_stride: 3            # ... the rounds before the last on every this-th point (the last on all)
  min_surface_points: 30     # a surface level holding fewer query points to a plane or a line (a scan of a few points, a map with no surfaces there) keeps the coarser level's pose and covariance: match.fallback, counted in status and bench
  threads: 1                 # >1: the normal equations summed in this many runs on numba's threads (bench: 2, as the peers)
odometry:
  voxel_size: 0.8         # m, KISS-ICP voxel size (its own default for 80 m; 0.5 and 1.0 lose a turn on 3.4 m steps)
  max_range: 80.0         # m, KISS-ICP range crop
  min_range: 1.5          # m
  max_points_per_voxel: 5 # points a voxel of KISS-ICP's local map keeps (its default 20: P2 step 52 vs 42 ms; 3 breaks)
  threads: 0              # KISS-ICP registration threads, 0: all cores (fieldloc eval sets cores / workers)
  max_iterations: 3       # KISS-ICP's ICP iterations per scan at most (its default 500): the matcher corrects the seed (odd key frames with stamps, with predict_from_track: step median 25-28 vs 40-50 ms, p95 32-38 vs 124-190 ms, ATE 0.0627 vs 0.0624 m; docs/matching.md)
  convergence_criterion: 0.0001  # KISS-ICP stops earlier when a step's norm (rad, m) is below this (its default)
  predict_from_track: true  # KISS-ICP predicts a stamped scan from the track's velocity (matched poses over their stamps), not its own last increment (bounded, it falls short: 8 odometry restarts a run, 0 with this)
  stamp_scaled: true      # without predict_from_track: KISS-ICP's prediction (its last increment) scaled to the gap between stamps (drops)
localizer:
  seed_disagreement_m: 1.0    # when KISS-ICP's prediction and the track's constant velocity differ by more than this
  seed_disagreement_deg: 5.0  # ... or this, the scan is matched from both and the likelier kept (needs stamps)
  search_below: 0.8       # a match with fewer inliers than this fraction (good ones: 0.80-0.98) triggers a wider search:
  search_yaw_deg: 180.0   #   the prediction turned by -180..180 deg (45: 10 of 12 drop draws kept, 180: 11) in steps of
  search_yaw_step_deg: 15.0
  search_shift_m: 3.0     #   and moved on an x/y grid of this step, -2..2 steps, around both predictions when
  search_shift_steps: 2   #   they disagree, ranked on the coarsest level (every 8th point),
  search_refine: 3        #   the best 3 matched; the likeliest match wins (search_below 0.0 turns it off)
ground:                   # the map's ground height and free space (matching/ground.py), a scan's own ground plane
  cell: 1.0               # m, edge of a ground cell (x, y)
  percentile: 5.0         # a cell's ground is near this low percentile of its map points' z
  band: 0.2               # m, the points within this of it carry the cell's ground plane
  min_points: 4           # ... at least this many, else the cell has no ground
  min_spread: 0.15        # ... spread over at least this fraction of the cell across their main direction (not a line: a kerb's edge, a wall's foot)
  max_slope_deg: 15.0     # the plane within this of level, and no neighbour's plane lower than this slope allows
  step: 0.3               # m, ... by more than this (a car roof, a wall's top is no ground)
  window: 3               # cells, the neighbourhood of that check (radius)
  fill: 3                 # cells; a cell without ground between ground cells at most this far on both sides (x, y or diagonal) gets their interpolated height (the road in a lidar's blind disc); 0: none
  clearance_low: 0.3      # m, a map point between this and clearance_high above the ground blocks its cell (not free)
  clearance_high: 2.0     # m, ... (higher: overhanging branches, wires, which a vehicle passes under)
  obstacle_points: 5      # map points in that band that block a cell (fewer: stray points, e.g. the mapping car's own body)
  scan_min_range: 3.0     # m, a scan's ground plane from its points this far (horizontal) ...
  scan_max_range: 25.0    # m, ... to this far from the lidar
  scan_cell: 1.0          # m, the lowest point of each column of this edge is a ground candidate
  scan_start_band: 0.5    # m, the first plane fits the columns within this of their median z ...
  scan_band: 0.1          # m, ... the later ones those within a tolerance shrinking to this
  scan_rounds: 5          # rounds of that plane fit
  scan_min_columns: 20    # columns on the final plane at least, else SCAN_NO_GROUND
  scan_max_tilt_deg: 20.0 # the scan's ground tilted more than this from the lidar's x/y plane is SCAN_NO_GROUND
mcl:                      # Monte Carlo localisation (relocalisation over several scans), particles over (x, y, yaw)
  particles_global: 20000 # drawn uniformly over the ground map's free cells at a map-wide start
  particles_local: 3000   # drawn within recovery.near_radius_m of the last good pose at a start near it
  particles_min: 300      # KLD-sampling keeps between these many particles after resampling
  particles_max: 20000
  kld_epsilon: 0.05       # KLD-sampling (Table 8.4): the KL divergence to the true posterior stays below this ...
  kld_z: 2.326            # ... with probability 1 - delta: the standard normal quantile of 1 - delta (delta 0.01)
  bin_xy_m: 1.0           # m, KLD-sampling's histogram bins in x and y
  bin_yaw_deg: 10.0       # deg, ... and in yaw
  points: 256             # scan points weighing the particles (every k-th of the matcher's query points)
  likelihood_power: 0.2   # particles weigh p(z | x)^this, the endpoints not being independent (bench-global, MCL only, KITTI / sim:
                          # 0.05: 95% / 90% in 8 / 7 scans; 0.1: 100% in 5; 0.2: 100% / 100% in 3.5 / 2; 0.4: 100% in 3 / 2)
  mode_xy_m: 3.0          # m, the particles' main mode: those within this of the likeliest particle ...
  mode_yaw_deg: 15.0      # deg, ... and within this of its yaw (the matcher's basin: --hard's 4 m and 20 deg)
  converged_mass: 0.8     # MCL has a candidate when its main mode holds this share of the weight (a second place
                          # as likely keeps it relocalising); the candidate is refined by the matcher and checked
recovery:                 # lost detection and relocalisation (the tracking state machine, docs/matching.md)
  track_inlier_fraction: 0.65 # a match with fewer inliers than this is LOST (KITTI key frames from 0.36 m off: 0.80-0.98; from 27 m and 34 deg off, wrong: 0.10-0.51)
  track_min_score: 0.0    # ... or a lower per-point log-likelihood at the finest level (correct: 0.16-0.63; wrong, as above: -5.9 to -1.7)
  track_max_sigma_m: 0.5  # m, ... or a larger position sigma (a degenerate direction; correct KITTI matches: up to 0.07)
  lost_scans: 2           # this many LOST scans in a row start RELOCALISING (near the last good pose first)
  confirm_scans: 1        # scans tracked from a candidate, each passing the checks, before it is TRACKING again
  auto: true              # scans with no initial pose start RELOCALISING map-wide (false: NO_INITIAL_POSE errors)
  near_radius_m: 30.0     # m, the first search after losing the track is within this of the last good pose
  search: true            # each relocalising scan also goes to the branch-and-bound search (relocalize section); false: MCL only
  near_scans: 2           # MCL near the last good pose starts over map-wide after this many scans without a candidate
  mcl_max_scans: 30       # MCL that has not converged after this many scans starts over map-wide
relocalize:               # global localisation with no prior (matching/search.py): branch and bound over x, y, yaw
  level: 0                # field level searched (0: the coarsest, 2 m); its node scores bound the boxes, its trilinear field scores the leaves
  leaf: 2.0               # m, translation step of the leaves (a leaf is one pose, at its box's centre)
  heights: 4              # quadtree heights above the leaves: the top boxes are leaf * 2^heights m (32 m)
  point_voxel: 2.0        # m, the levelled scan is voxelised to this for the search ...
  max_points: 150         # ... and thinned to at most this many points (the cost is points x nodes; KITTI: 300 took 5.5 s median, 150 with the yaw below 1.4 s, both 20/20)
  above_ground: 0.3       # m, only points this far above the scan's ground plane search (the ground tells no place from another)
  yaw_range_percentile: 50.0   # yaw step = level resolution / this percentile of the points' range (Olson: those points move one node a step; 90: half the step, twice the nodes) ...
  max_yaw_step_deg: 5.0   # ... and at most this
  space: ground           # leaves on every ground cell (ground), or only on free ones (free: the mapping car's own points block 20 % of KITTI's path)
  max_candidates: 4       # distinct places enumerated best first at most (each refined by the matcher)
  window: 0.03            # nats per point: enumeration stops when every leaf left scores this far below the best (no runner-up within it: the best is unique)
  distinct_m: 3.0         # m, places closer than this ...
  distinct_deg: 10.0      # ... and within this yaw are one place
  accept_margin: 0.1      # nats per point (finest level): the best refined place must beat the runner-up by this to be accepted,
                          # and pass the recovery section's checks
  max_nodes: 2000000      # boxes and leaves computed at most per search (then the best found so far; a budget, not a bound)
motion:                   # motion models: noise of odometry between-factors and of dead reckoning
  odometry_alpha: [0.1, 0.01, 0.1, 0.01]   # alpha1..4 of the odometry model (rot from rot, rot from trans, trans from trans, trans from rot); `fieldloc calibrate motion` fits them
  velocity_alpha: [0.01, 0.01, 0.01, 0.01, 0.01, 0.01]   # alpha1..6 of the velocity model (variances per v^2, w^2)
  velocity_scale: [1.0, 1.0]   # true / commanded forward and angular velocity (fitted by calibrate motion)
  sigma_z: 0.1            # m per increment, z noise beside the planar model (0.01 let KISS-ICP's z override the match: fused KITTI P2 0.082 m; 0.1: 0.069)
  sigma_roll_pitch: 0.02  # rad per increment, roll and pitch noise likewise
  floor_sigma_xy: 0.01    # m per sqrt(s), added noise so a standing robot's increment is never exact
  floor_sigma_yaw: 0.005  # rad per sqrt(s), likewise for heading
  spot_turn_below: 0.2    # m, a shorter increment is a turn on the spot (rot1 = 0) for the odometry model's noise
landmarks:                # range-bearing landmark sightings
  map: null               # landmark map file (.yaml or .csv); null: no landmarks
  map_sigma_min: 0.001    # m, a landmark whose map sigma is at least this has its position as a state (prior: that sigma); below, exact
  range:                  # range error: constant bias, white sigma, and a correlated part (Gauss-Markov per landmark)
    {bias: 0.0, sigma: 0.1, sigma_correlated: 0.0, tau: 10.0}   # fractions of the range (range_relative) or m; s
  bearing:                # bearing error likewise (rad, rad, rad, s)
    {bias: 0.0, sigma: 0.03, sigma_correlated: 0.0, tau: 10.0}
  elevation:              # elevation error likewise (rad); white only is used
    {bias: 0.0, sigma: 0.03, sigma_correlated: 0.0, tau: 10.0}
  range_sigma_per_m: 0.0  # white range sigma grows by this per metre of range
  range_relative: false   # range bias, sigma and sigma_correlated are fractions of the range (a scale error), not metres
  adapt_count: 400.0      # online noise scale: each accepted sighting moves it by 1/adapt_count of its innovation's say; 0 off (400: the best NLL on MRCLAM robots 2-5)
  noise_spread: trimmed   # calibration of sighting sigmas: mad (robust MAD) or trimmed (variance within 5 MAD sigmas)
  offset_state: true      # estimate a sensor offset (range, bearing) shared by every landmark online
  offset_sigma: [0.01, 0.01]   # prior sigma of that offset (range in the range's units, bearing rad); calibration fits it
  lever_sigma: 0.0        # m, prior sigma of the sensor's (x, y) in the base frame, a state learned online; 0 off (bench-landmarks: 0.05)
  range_slope_sigma: 0.0  # prior sigma of the sensor's range-error slope against the bearing (per rad), learned online; 0 off (bench-landmarks: 0.05)
  range_by_bearing: [0.0, 0.0]   # relative range error c1 b + c2 b^2 in the measured bearing b, taken out (range_relative only)
  range_by_bearing_fit: true     # bench-landmarks fits range_by_bearing on the other robots
  common_state: true      # estimate the error part shared by every landmark seen at one time (Gauss-Markov) online
  common_sigma: [0.0, 0.005]   # its stationary sigma (range in the range's units, bearing rad); calibration fits it
  common_tau: [10.0, 10.0]     # s, its correlation time (range, bearing)
  common_fast_sigma: [0.0, 0.0]   # sigma of the part shared by the landmarks of one instant only (white in time)
  common_fast_fit: true   # bench-landmarks fits common_fast_sigma on the other robots
  latency: 0.0            # s, sightings are taken this long before their stamp (moved to the stamp by the odometry)
  latency_fit: true       # bench-landmarks fits the latency on the other robots (bearing error against turn rate)
  huber_k: 2.0            # Huber threshold (in sigmas) of the sighting factors
  gate_chi2: 9.21         # chi-square gate of a sighting's innovation (99% for 2 dof)
  ambiguity_ratio: 0.1    # an unlabelled sighting is ambiguous when the runner-up is at least this likely
  reassociate: true       # a labelled sighting failing its gate is tested against every landmark, kept when one fits clearly
  reassociate_chi2: 1000.0   # ... when its misfit to its label is over this (chi-square; a gross mislabel, not the pose's drift)
  z_det: 0.95             # detection model: weight of a true detection
  z_fp: 0.05              # ... and of a false positive (uniform over range and bearing)
  r_max: 10.0             # m, the false positives' range
fusion:
  enabled: false          # track with the GTSAM smoother (landmarks.FusedLocalizer) instead of matching alone
  odometry_gate_chi2: 22.46   # an odometry increment farther than this (6 dof, 99.9%) from the scan match is not trusted
  relinearize_threshold: 0.01   # iSAM2 relinearisation threshold
  relinearize_skip: 10    # iSAM2 checks for relinearisation every this many updates
  adapt_motion: false     # learn a scale on the odometry noise online too (the pose's share of each innovation)
  lag: 1.0                # s, fixed-lag smoother window (older poses marginalised); 0: keep every pose (plain iSAM2)
service:
  prefix: fieldloc        # Zenoh key prefix: <prefix>/<robot>/scan, <prefix>/map/info, ...
  log_interval: 5.0       # s between the service's per-robot log lines (rate, latency, state)
  max_robots: 64          # messages naming further robots are rejected (TOO_MANY_ROBOTS status on their status key, logged)
  inbox: 32               # initial poses and landmark messages queued per robot at most (more are dropped, counted)
  workers: 2              # with processes 0: threads that take ready robots in turn (a slow robot holds one at most)
  processes: 2            # child processes holding the trackers, robots spread over them (4 robots: 66-71% vs 83% dropped)
  rebalance_interval: 2.0 # s between checks of the tracker processes' drop rates (the share of their robots' scans dropped); 0: off
  rebalance_gap: 0.1      # ... when one process's exceeds another's by more than this, one of its tracking robots moves there (resumed from its last pose)
  debug: false            # for `fieldloc view`: map/cloud, map/landmarks queryables and <robot>/debug/scan (docs/service.md)
  debug_rate: 2.0         # Hz per robot at most of <robot>/debug/scan (its downsampled scan in the map frame)
  debug_points: 5000      # points of one debug scan at most (a stride through the scan)
  debug_map_points: 200000  # points of the map/cloud reply at most (a stride through the map)
  max_scan_rate: 50.0     # Hz: a robot's scans beyond this many within 1 s are rejected (RATE_LIMITED), never queued; 0 off
  max_payload_bytes: 33554432  # a message larger than this (32 MiB) is rejected (PAYLOAD_TOO_LARGE) before it is copied
  stale_after: 30.0       # s without input from a robot: it is stale, its track, slot, counters and publishers freed; 0 never
  state_dir: null         # folder for each robot's trajectory log (<robot>.tum) and checkpoint (<robot>.checkpoint.json); null off
  state_sync: 0.5         # s between fsyncs of the trajectory logs and rewrites of the checkpoints (each line is flushed first)
  resume_max_age: 60.0    # s: at start-up (or when a stale robot comes back) a checkpoint at most this old resumes its track
  cluster_connect_timeout: 5.0  # s for `serve --cluster` to reach a Zenoh router, else CLUSTER_UNREACHABLE
  cluster_robot_timeout: 10.0   # s without input after which a cluster's instances forget a robot (rebalancing)
robot:
  T_base_lidar: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]  # x y z (m) roll pitch yaw (deg) of the lidar in the base frame
