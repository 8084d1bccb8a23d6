# Parameters of the activeloc_ros nodes, for
# `--ros-args --params-file config/params/nodes.yaml` (installed to
# share/activeloc_ros/config/params/nodes.yaml). Not a mission: missions are config/*.yaml.
# Keys are node names without a namespace (they match /robot_sim, /stereo_sensor, /kf); for
# nodes started in a namespace use '/<ns>/robot_sim:' or '/**/robot_sim:'.
# Reference: the module docstrings of activeloc_ros/nodes/*_node.py.
robot_sim:
  ros__parameters:
    mission: hex10                 # read-only: preset name or YAML path (start pose)
    # start: [-50.0, 0.0, 0.0]     # read-only [x, y, yaw]; default: the mission's robot.start
    # max_speed_mps: 2.0           # (0, 1000] m/s; default: the mission's robot.max_speed_mps
    time_scale: 1.0                # [0.1, 1e4] simulated seconds per wall-clock second
    publish_rate_hz: 20.0          # read-only, [0.1, 1000]
    frame_id: map                  # read-only
    # robot_pose_type: PoseStamped # read-only: PoseStamped | Odometry | PoseWithCovarianceStamped
    # seed: 0                      # read-only: pose bias, white pose noise, stop-short/abort draws
    # pose_noise_stddev: [0.0, 0.0, 0.0]     # white noise [x, y, yaw] (m, m, rad) on robot_pose
    # pose_bias_stddev: [0.0, 0.0, 0.0]      # read-only: a constant bias drawn once per run
    # pose_bias: [0.0, 0.0, 0.0]             # an explicit constant bias
    # declared_pose_stddev: [0.0, 0.0, 0.0]  # covariance in messages; default pose_noise_stddev
    # stop_short_m: 0.0            # [0, 1000] each goal ends up to this far short of it
    # abort_probability: 0.0       # [0, 1] a goal is given up partway (goal_aborted)
    # state_file: ''               # read-only: JSON state (pose, drive), restored at start
    # occupied_thresh: 0.65        # read-only [0, 1]: map cells with v / 100 >= this are obstacles (default: the mission map file's)
    # allow_unknown: false         # read-only: unknown map cells are free (default: the mission's map.allow_unknown)
    # robot_radius_m: 0.3          # read-only [0, 100] m: obstacle inflation (default: the mission's map.robot_radius_m)

stereo_sensor:
  ros__parameters:
    mission: hex10                 # read-only: true target positions and sensor model
    noise_mode: gaussian           # gaussian | pixel
    seed: 0                        # read-only, >= 0
    dropout: 0.0                   # [0, 1] probability of no measurement when visible
    fresh_pose_timeout_s: 0.5      # [0, 60] wait for a robot_pose newer than the request
    # robot_pose_type: PoseStamped # read-only: PoseStamped | Odometry | PoseWithCovarianceStamped
    # camera_mount: [0.0, 0.0, 0.0]  # read-only [x, y, yaw] of the rig in the base frame
    # pose_stddev: [0.0, 0.0, 0.0]   # [x, y, yaw] used where robot_pose has no covariance
    # state_file: ''               # read-only: JSON state (random streams, hits, last pictures)
    # report_all: false            # read-only: a camera: every visible target on stereo/detections
    # clutter_rate: 0.0            # [0, 100] report_all: Poisson mean false detections per picture
    # rate_hz: 0.0                 # [0, 100] report_all: also a picture at this rate (node clock)
    # camera_frame: stereo_camera  # read-only: frame_id of stereo/detections and camera_info
    # occupied_thresh: 0.65        # read-only [0, 1]: map cells with v / 100 >= this are obstacles (default: the mission map file's)
    # allow_unknown: false         # read-only: unknown map cells are free (default: the mission's map.allow_unknown)
    # robot_radius_m: 0.3          # read-only [0, 100] m: obstacle inflation (default: the mission's map.robot_radius_m)

kf:
  ros__parameters:
    mission: hex10                 # read-only: target priors
    gate_enabled: true
    gate_probability: 0.999        # [0.001, 0.99999] chi-square (2 dof) gate probability
    # max_consecutive_rejections: 5  # read-only [0, 1000]; 0 disables the lock-out recovery
    # measurement_model: world     # read-only: the filter after hand-over: world (KF on triangulated points) | pixel
    # pose_tolerance_s: 0.001      # how far a robot_pose stamp may be from a measurement's
    # max_future_s: 10.0           # [0, 1e6] s a measurement stamp may lie ahead of now
    noise_mode: gaussian           # read-only: the stereo_sensor's (its detection model: what a miss says)
    dropout: 0.0                   # read-only [0, 1]: the stereo_sensor's
    seed: 0                        # read-only, >= 0: seed of the sample beliefs
    # robot_pose_type: PoseStamped # read-only: PoseStamped | Odometry | PoseWithCovarianceStamped
    # camera_mount: [0.0, 0.0, 0.0]  # read-only [x, y, yaw] of the rig in the base frame
    # pose_stddev: [0.0, 0.0, 0.0]   # [x, y, yaw] used where robot_pose has no covariance
    # state_file: ''               # read-only: JSON state (every belief), restored at start
    # clutter_rate: 1.0            # stereo/detections: the detector's mean false detections per picture
    # association: jpda            # jpda | gnn
    # intrinsics_source: mission   # read-only: mission | camera_info (stereo/{left,right}/camera_info)
    # camera_frame: stereo_camera  # read-only: the frame_id stereo/detections must carry
    # detections_qos: kept         # read-only: kept | reliable | sensor_data (match your detector)
    # occupied_thresh: 0.65        # read-only [0, 1]: map cells with v / 100 >= this are obstacles (default: the mission map file's)
    # allow_unknown: false         # read-only: unknown map cells are free (default: the mission's map.allow_unknown)
    # robot_radius_m: 0.3          # read-only [0, 100] m: obstacle inflation (default: the mission's map.robot_radius_m)

planner:
  ros__parameters:
    mission: hex10                 # read-only: must be the mission the policy was solved for
    policy_file: ''                # read-only: .npz from `activeloc precompute`; '' = solve at start
    planner: dp                    # read-only: dp | greedy | nearest | random | arvi | an entry-point planner's name
    seed: 0                        # read-only, seed of the random baseline
    budget_s: 1.0                  # read-only [0.001, 600] s of wall clock per arvi decision
    goal_tolerance_m: 0.25         # [1e-4, 10] m arrival tolerance (Nav2's default)
    yaw_tolerance_rad: 0.25        # [1e-4, 3.2] rad arrival heading tolerance (Nav2's default)
    goal_stall_s: 2.0              # [0.01, 600] s standing still outside the tolerance: send again
    max_goal_attempts: 5           # [1, 1000] sends of a goal; then observe where the robot stands (with a map: unreachable)
    goal_timeout_s: 0.0            # [0, 1e6] s (node clock) to reach a goal, else unreachable; 0 = 10 s + 3 x path length / max speed
    observe_timeout_s: 5.0         # [0.01, 600] s (node clock) before an observation counts as a miss
    stale_timeout_s: 5.0           # [0.01, 3600] s (node clock): no goal while robot_pose is older
    tick_hz: 50.0                  # read-only [1, 1000] state-machine rate
    noise_mode: gaussian           # read-only: the stereo_sensor's, for the search views
    dropout: 0.0                   # read-only [0, 1]: the stereo_sensor's, for the search views
    # robot_pose_type: PoseStamped # read-only: PoseStamped | Odometry | PoseWithCovarianceStamped
    # camera_mount: [0.0, 0.0, 0.0]  # read-only [x, y, yaw] of the rig in the base frame
    # pose_stddev: [0.0, 0.0, 0.0]   # [x, y, yaw] used where robot_pose has no covariance
    # autostart: true              # read-only: configure and activate at start (lifecycle)
    # state_file: ''               # read-only: JSON state (logs, phase, goal), restored at configure
    # occupied_thresh: 0.65        # read-only [0, 1]: map cells with v / 100 >= this are obstacles (default: the mission map file's)
    # allow_unknown: false         # read-only: unknown map cells are free (default: the mission's map.allow_unknown)
    # robot_radius_m: 0.3          # read-only [0, 100] m: obstacle inflation (default: the mission's map.robot_radius_m)
