"""The registry of fieldloc's error codes: every code a FieldlocError, a status or a log line carries, with one line
of meaning each (docs/service.md's error tables are generated from it). Imports nothing."""

from enum import StrEnum, auto


class Code(StrEnum):
    """An error code; equal to (and JSON-encoded as) its name, with its meaning in `.meaning`."""

    meaning: str

    @staticmethod
    def _generate_next_value_(name: str, start: int, count: int, last_values: list) -> str:
        return name  # auto() is the member's own name, as on the wire

    def __new__(cls, value: str, meaning: str) -> "Code":
        member = str.__new__(cls, value)
        member._value_ = value
        member.meaning = meaning
        return member

    # a robot's inputs to the service (a status's last_error, or rejected at the limits)
    DECODE_FAILED = auto(), "not little-endian ROS 2 CDR of the expected type, or truncated"
    SCAN_FIELDS = auto(), "no float32 `x`, `y` or `z`"
    SCAN_SIZE = auto(), "data length, `row_step`, `point_step` and field offsets disagree"
    SCAN_NONFINITE = auto(), ("every point NaN/Inf, or any NaN/Inf while `is_dense` is set. With `is_dense` false, "
                              "non-finite points are dropped and the rest are used.")
    SCAN_EMPTY = auto(), "no points, or none left after the range crop"
    SCAN_TOO_LARGE = auto(), "more points than `preprocess.max_points`"
    SCAN_TIMES = auto(), "NaN/Inf in the time field, or not one time per point"
    STAMP_BACKWARDS = auto(), ("a scan stamp not after the robot's last scan. An initial pose resets this check, so "
                               "a robot can replay from the start.")
    NO_INITIAL_POSE = auto(), ("a scan before any initial pose, when the tracker does not relocalise "
                               "(`recovery.auto: false`, or a map without ground)")
    POSE_INVALID = auto(), "NaN/Inf or a non-unit quaternion in an initial pose"
    POSE_FRAME = auto(), "an initial pose in a frame other than `map`"
    LANDMARKS_INVALID = auto(), "malformed landmark JSON, or not the documented shape (a sightings CSV likewise)"
    LANDMARKS_UNUSED = auto(), "landmarks while the tracker is not the fused one (`fusion.enabled: false`)"
    OBSERVATION_INVALID = auto(), ("one sighting of a landmark message not of the documented shape (not an object, "
                                   "an unknown key, a bad id, a missing, non-finite or negative value); it is "
                                   "turned down and the message's others are used")
    OUT_OF_ORDER = auto(), ("a scan or sightings stamped before the last ones used (by the fused tracker or the "
                            "smoother, or a sightings CSV's earlier rows)")
    STAMP_MISSING = auto(), "a scan without a stamp given to the fused tracker, which orders scans and sightings by it"
    INTERNAL_ERROR = auto(), ("an unexpected exception in the tracker. It is logged with its traceback, and the robot "
                              "continues.")
    TRACKER_DIED = auto(), (
        "the tracker process holding this robot died (for example killed by the kernel). The input in hand gets this "
        "error and a fresh process starts; each of its robots that was `TRACKING` resumes there from the last pose "
        "published for it (a `resume` status, then tracking from its next scan); the others start again as new "
        "robots (relocalised, or waiting for an initial pose); the other processes' robots are not touched.")
    PAYLOAD_TOO_LARGE = auto(), ("a message over `service.max_payload_bytes` (default 32 MiB), rejected in the Zenoh "
                                 "callback before its bytes are copied (`stamp` null)")
    RATE_LIMITED = auto(), ("a scan beyond `service.max_scan_rate` (default 50) accepted within the last second for "
                            "this robot, rejected on arrival, never queued (`stamp` null)")
    ROBOT_ID_INVALID = auto(), ("a robot id outside `[A-Za-z0-9_-]+`, `map` or `robots`, none given to the client, "
                                "or a certs robot list that is not distinct ids apart from the service's and viewer's")
    TOO_MANY_ROBOTS = auto(), "a message from a robot beyond `service.max_robots`: refused, the robot is told so"
    # the service's queries, state and processes
    ROBOT_UNKNOWN = auto(), "a query or a bench names a robot the service (or the dataset) does not have"
    NO_SCAN = auto(), "a relocalisation requested for a robot that has sent no scan yet"
    RELOCALISE_UNAVAILABLE = auto(), "a relocalisation asked of a map without ground, which the search needs"
    STATE_DIR_UNWRITABLE = auto(), "the state folder (`service.state_dir`) cannot be created"
    STATE_LOG_FAILED = auto(), ("a robot's trajectory log cannot be written or synced (the pose is published all "
                                "the same)")
    STATE_LOG_CORRUPT = auto(), "a trajectory log line that is malformed other than torn at the end by a crash"
    CACHE_UNWRITABLE = auto(), "no file can be made in FIELDLOC_CACHE for the tracker processes' shared field"
    CLUSTER_UNREACHABLE = auto(), ("no router reached at the `--connect` endpoints within "
                                   "`service.cluster_connect_timeout` s (5), or no `--connect` endpoint at all: an "
                                   "instance never serves alone")
    CLUSTER_MAP_MISMATCH = auto(), ("an instance of the same cluster name serves another map (another digest). "
                                    "Checked before the field loads; for two started at once the younger fails and "
                                    "the older leaves it out. The message names both instances' map files and digests")
    CLUSTER_NAME_INVALID = auto(), "a name outside `[A-Za-z0-9_-]+`"
    ROBOT_TWO_OWNERS = auto(), ("a log warning, not an error: another instance publishes poses of a robot this one "
                                "serves")
    # clients of the service
    SERVICE_UNREACHABLE = auto(), ("no fieldloc service answered in time (map/info, a query, or a `fieldloc serve` "
                                   "the bench started)")
    SERVICE_TIMEOUT = auto(), "replay: no status for the robot's initial pose within the timeout"
    STATUS_INVALID = auto(), "a status message that is not the service's JSON"
    REPLY_INVALID = auto(), "a reply to a query that is not the service's JSON"
    ZENOH_CONFIG = auto(), "an unknown `--mode`, or a Zenoh config file that cannot be read or parsed"
    ZENOH_OPEN = auto(), "the Zenoh session cannot be opened (the message gives zenoh's reason)"
    CERTS_DIR_NOT_EMPTY = auto(), "`fieldloc certs` into a folder that exists and is not empty"
    CRYPTOGRAPHY_MISSING = auto(), "`fieldloc certs` without the cryptography package (the security extra)"
    VIEW_NOT_INSTALLED = auto(), "the view without rerun-sdk (the view extra)"
    HYPOTHESIS_MISSING = auto(), "`fieldloc bench-reliability` without hypothesis (the test extra)"
    VIEW_OPTIONS = auto(), "`fieldloc view` with neither or both of `--web` and `--save`"
    PORT_IN_USE = auto(), "the view's port on 127.0.0.1 is taken"
    VIEWER_FAILED = auto(), "the bench's `fieldloc view` did not start, or exited with an error"
    # files: config, maps, fields, clouds
    CONFIG_INVALID = auto(), "a config file that cannot be read, or a value its schema (or the map's field) refuses"
    CLOUD_FORMAT = auto(), "a point-cloud file of an unknown format (not .pcd, .ply, .bin, .las, .laz)"
    CLOUD_UNREADABLE = auto(), "a point-cloud file that does not exist or cannot be read whole"
    MAP_UNREADABLE = auto(), "no such map file"
    MAP_EMPTY = auto(), "a map, or the scans chosen to build one, with no finite points"
    MAP_INVALID = auto(), "a map with non-finite points given to the field build"
    MAP_NO_GROUND = auto(), "no ground plane found in the map (needed to relocalise)"
    MAP_NO_FREE_SPACE = auto(), "the ground map has no free cell to sample particles on"
    FIELD_CACHE_INVALID = auto(), "a likelihood-field cache file that cannot be loaded (it is rebuilt)"
    LANDMARK_MAP_INVALID = auto(), ("a landmark map that is missing, unparsable, of an unknown format, empty, or with "
                                    "a duplicate id, a bad position or a negative sigma")
    # datasets
    DATASET_INVALID = auto(), ("a dataset folder without scans, an MRCLAM log that is missing or malformed, or a "
                               "simulate.json that is not simulate's arguments")
    DATASET_EMPTY = auto(), "a dataset, bag topic or selection (offset, every) with no scans"
    DATASET_OPTION = auto(), "a bag's options (topic, groundtruth file) given for a folder dataset"
    POSES_MISSING = auto(), "a command that needs the ground truth on a dataset without poses"
    POSES_INVALID = auto(), "a KITTI poses.txt line that is not 12 finite numbers"
    POSES_MISMATCH = auto(), "the ground truth's number of poses differs from the number of scans"
    TIMES_INVALID = auto(), "a times.txt that cannot be read as numbers"
    TIMES_MISMATCH = auto(), "times.txt's number of stamps differs from the number of scans"
    CALIB_INVALID = auto(), "a KITTI calib.txt without a 'Tr:' line of 12 finite numbers, or missing when needed"
    GROUNDTRUTH_INVALID = auto(), "a ground-truth file (TUM or KITTI) that cannot be read, is empty or malformed"
    GROUNDTRUTH_UNMATCHED = auto(), "a scan with no ground-truth pose within the stamp tolerance"
    BAG_INVALID = auto(), "a bag that is missing, unreadable, or whose PointCloud2 cannot be decoded"
    BAG_TOPIC = auto(), "a bag with no PointCloud2 topic, several and none named, or the named one not among them"
    SIMULATE_INVALID = auto(), "`fieldloc simulate` arguments out of range, or its folder exists and is not empty"
    # the command line's own inputs
    INITIAL_POSE_INVALID = auto(), "`--initial-pose` (or `--near`) not six numbers 'x y z roll pitch yaw'"
    INITIAL_POSE_MISSING = auto(), "no ground truth for the first scan's pose, and no `--initial-pose`"
    NEAR_INVALID = auto(), "`--near` without `--radius`, or a radius that is not > 0 m"
    SCAN_INDEX = auto(), "`--scan` out of the dataset's range"
    VARIANT_INVALID = auto(), "`--variant` not NAME=CONFIG.yaml"
    SPEC_INVALID = auto(), "an eval spec that cannot be read or is not of the documented shape"
    SCHEDULER_UNREACHABLE = auto(), "`--scheduler`: the Dask scheduler cannot be reached"
    EVAL_EMPTY = auto(), "an eval run with no scored scans among those localised"
    REPORT_INVALID = auto(), ("`fieldloc report` input that is not a bench JSON, a second run of the same bench, or a "
                              "README without its results block")
    BENCH_INVALID = auto(), "an unknown `--stream` or `--part` of a bench"
    BENCH_EMPTY = auto(), "a bench with no scored query scans"
    BENCH_GLOBAL_SMALL = auto(), "bench-global on a drive with no scan 50-200 m away to kidnap the robot to"
    PEER_UNKNOWN = auto(), "`--peers` names a matcher the bench does not know"
    CLUSTER_UNSETTLED = auto(), "the failover bench's instances did not agree on the robots' owners in time"
    # learning and calibrating the models
    CALIBRATION_EMPTY = auto(), "no beams or endpoints to learn the sensor model from"
    CALIBRATION_NO_POSES = auto(), "sensor calibration on a dataset without poses"
    CALIBRATION_SCANS = auto(), "a calibration scan range not A-B, or with no odd scans in the dataset"
    CALIBRATION_NO_DATA = auto(), ("too few moving windows or sightings (or no other robot) to fit the motion or "
                                   "sighting models on")
    # the models' and searches' own checks
    MOTION_BAD_INPUT = auto(), "a motion model given arrays of the wrong shape, non-finite values or a dt <= 0"
    DETECTION_BAD_INPUT = auto(), "the detection model given arrays of the wrong shape"
    DETECTION_BAD_PARAMS = auto(), "detection-model parameters out of range (z_det + z_fp not 1, r_max <= 0)"
    ASSOCIATION_BAD_INPUT = auto(), "data association given arrays of the wrong shape, or an S not positive definite"
    ASSOCIATION_BAD_PARAMS = auto(), "data association's gate_chi2 <= 0 or ambiguity_ratio outside (0, 1]"
    TRIANGULATION_BAD_INPUT = auto(), "triangulation given arrays of the wrong shape, non-finite or negative values"
    TRIANGULATION_DEGENERATE = auto(), "too few landmarks, or ones placed so that the fix is ambiguous"
    SCAN_SHAPE = auto(), "scan points that are not an (N, 3) array"
    SCAN_NO_GROUND = auto(), "no ground plane found in the scan (the search levels the scan on it)"
    SCAN_FLAT = auto(), "a scan with nothing standing above its ground for the search to match"
    SEARCH_EMPTY = auto(), "no ground cell to search (map-wide, or within the radius of the given pose)"
    POSE_OFF_GROUND = auto(), "a position that is not on the map's ground"
