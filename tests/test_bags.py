"""Bag datasets: ROS 1, ROS 2 (sqlite3, mcap) and bare MCAP files written here with rosbags, read back exactly;
ground truth by stamp (TUM) and by line (KITTI); topic choice; damaged bags; the map builder on a bag."""

import pickle
import shutil

import numpy as np
import pytest
from conftest import KITTI, plane_points
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation

from fieldloc.matching.cloud import read_points
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.se3 import inverse, pose_from_xyzrpy, transform_points
from fieldloc.service.datasets.kitti import dataset_map, open_dataset, write_kitti_poses

ROS1 = get_typestore(Stores.ROS1_NOETIC)
ROS2 = get_typestore(Stores.ROS2_HUMBLE)
PC2 = "sensor_msgs/msg/PointCloud2"
DATATYPES = {np.dtype("<f4"): 7, np.dtype("<u4"): 6}  # PointField FLOAT32, UINT32
STAMPS = 1700000000.0 + 0.1 * np.arange(5)  # header stamps; the bag's receive times are 0.05 s later


def cloud_msg(types, stamp: float, points: np.ndarray, extra: dict | None = None):
    """A PointCloud2 with float32 x, y, z and then the `extra` fields (name -> (N,) array of a DATATYPES type)."""
    columns = {"x": points[:, 0], "y": points[:, 1], "z": points[:, 2], **(extra or {})}
    dtype = np.dtype([(k, v.dtype.newbyteorder("<")) for k, v in columns.items()])
    record = np.zeros(len(points), dtype)
    for k, v in columns.items():
        record[k] = v
    T, PF = types.types["builtin_interfaces/msg/Time"], types.types["sensor_msgs/msg/PointField"]
    sec, nanosec = int(stamp), int(round((stamp - int(stamp)) * 1e9))
    header = types.types["std_msgs/msg/Header"](stamp=T(sec=sec, nanosec=nanosec), frame_id="lidar",
                                                **({"seq": 0} if types is ROS1 else {}))
    fields = [PF(name=k, offset=dtype.fields[k][1], datatype=DATATYPES[dtype[k]], count=1) for k in columns]
    return types.types[PC2](
        header=header,
        height=1, width=len(points), fields=fields, is_bigendian=False, point_step=dtype.itemsize,
        row_step=dtype.itemsize * len(points), data=np.frombuffer(record.tobytes(), np.uint8), is_dense=True)


def write_bag(path, clouds: dict, ros1: bool = False, storage=StoragePlugin.SQLITE3, other_topic: bool = False):
    """A bag with `clouds` {topic: [(stamp, points, extra)]}, each message received 0.05 s after its stamp."""
    types = ROS1 if ros1 else ROS2
    writer = Writer1(path) if ros1 else Writer2(path, version=9, storage_plugin=storage)
    serialize = types.serialize_ros1 if ros1 else types.serialize_cdr
    with writer:
        for topic, messages in clouds.items():
            connection = writer.add_connection(topic, PC2, typestore=types)
            for stamp, points, extra in messages:
                receive_ns = int(round(stamp * 1e9)) + 50_000_000
                writer.write(connection, receive_ns, serialize(cloud_msg(types, stamp, points, extra), PC2))
        if other_topic:
            connection = writer.add_connection("/chatter", "std_msgs/msg/String", typestore=types)
            writer.write(connection, 1, serialize(types.types["std_msgs/msg/String"](data="hi"), "std_msgs/msg/String"))
    return path


def known_clouds(n: int = 5, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.normal(0, 10, (50 + 7 * k, 3)).astype(np.float32) for k in range(n)]


def stream(clouds, stamps=STAMPS, extra=None):
    return [(s, c, extra(c) if extra else None) for s, c in zip(stamps, clouds)]


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_ros2_bag_reads_back_exactly(tmp_path, storage):
    clouds = known_clouds()
    plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
    bag = write_bag(tmp_path / "bag", {"/points": stream(clouds)}, storage=plugin)
    storage_file = bag / f"bag.{'db3' if storage == 'sqlite3' else 'mcap'}"
    for path in (bag, storage_file):  # the rosbag2 folder and its bare storage file
        ds = open_dataset(path)
        assert len(ds) == 5 and ds.poses is None and ds.unscored == set()
        for i in (3, 0, 4, 1):  # random access
            assert np.array_equal(ds.scan(i), clouds[i]) and ds.scan(i).dtype == np.float32
            assert ds.scan_times(i) is None
        assert np.allclose([ds.stamp(i) for i in range(5)], STAMPS, atol=1e-6, rtol=0)  # header, not receive time
        assert ds.name(-1) == f"{path}:/points#4"


def test_ros1_bag_with_intensity_and_point_times(tmp_path):
    clouds = known_clouds()

    def extra(c):
        return {"intensity": np.linspace(0, 1, len(c), dtype=np.float32),
                "t": (np.arange(len(c)) * 1000 + 5000).astype(np.uint32)}  # ns since the sweep's start, Ouster-like
    bag = write_bag(tmp_path / "run.bag", {"/velodyne_points": stream(clouds, extra=extra)}, ros1=True)
    ds = open_dataset(bag)
    assert len(ds) == 5 and ds.name(2) == f"{bag}:/velodyne_points#2"
    for i in (4, 1, 2):
        assert np.array_equal(ds.scan(i), clouds[i])
        assert np.allclose(ds.scan_times(i), np.linspace(0, 1, len(clouds[i])))
    assert np.allclose([ds.stamp(i) for i in range(5)], STAMPS, atol=1e-6, rtol=0)
    again = pickle.loads(pickle.dumps(ds))  # for process pools: the copy opens its own reader
    assert np.array_equal(again.scan(3), clouds[3])


def tum_line(stamp: float, T: np.ndarray) -> str:
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    return " ".join(f"{v:.9f}" for v in (stamp, *T[:3, 3], *q))


def truth(k: int) -> np.ndarray:
    return pose_from_xyzrpy(2.0 * k, 0.5 * k, 0.1, 0.0, 0.0, 10.0 * k)


def test_tum_groundtruth_matched_by_stamp(tmp_path):
    bag = write_bag(tmp_path / "bag", {"/points": stream(known_clouds())})
    # each scan's pose 4 ms before or after its stamp, decoys 50 ms after, written in reverse order, with a comment
    lines = [tum_line(s + (0.004 if k % 2 else -0.004), truth(k)) for k, s in enumerate(STAMPS)]
    lines += [tum_line(s + 0.05, pose_from_xyzrpy(99, 99, 99, 0, 0, 0)) for s in STAMPS]
    (tmp_path / "gt.tum").write_text("# stamp x y z qx qy qz qw\n" + "\n".join(lines[::-1]) + "\n")
    ds = open_dataset(bag, groundtruth=tmp_path / "gt.tum")
    assert len(ds.poses) == 5
    for k in range(5):
        assert np.allclose(ds.poses[k], truth(k), atol=1e-8)

    del lines[3]  # scan 3 has only the decoy 46 ms away
    (tmp_path / "gap.tum").write_text("\n".join(lines) + "\n")
    with pytest.raises(FieldlocError, match=r"gap.tum: no pose within 0.01 s of scan 3 \(stamp 1700000000.300000") as e:
        open_dataset(bag, groundtruth=tmp_path / "gap.tum")
    assert e.value.code == "GROUNDTRUTH_UNMATCHED"
    (tmp_path / "bad.tum").write_text("1700000000.0 1 2 3 0 0 0 0\n")
    with pytest.raises(FieldlocError, match="bad.tum: quaternion norm 0") as e:
        open_dataset(bag, groundtruth=tmp_path / "bad.tum")
    assert e.value.code == "GROUNDTRUTH_INVALID"


def test_kitti_groundtruth_by_line(tmp_path):
    bag = write_bag(tmp_path / "mcapbag", {"/points": stream(known_clouds())}, storage=StoragePlugin.MCAP)
    write_kitti_poses(tmp_path / "poses.txt", [truth(k) for k in range(5)])
    ds = open_dataset(bag, groundtruth=tmp_path / "poses.txt")
    assert all(np.allclose(ds.poses[k], truth(k), atol=1e-6) for k in range(5))
    write_kitti_poses(tmp_path / "other.txt", [truth(k + 1) for k in range(5)])
    assert ds.cache_key != open_dataset(bag, groundtruth=tmp_path / "other.txt").cache_key
    write_kitti_poses(tmp_path / "four.txt", [truth(k) for k in range(4)])
    with pytest.raises(FieldlocError, match="four.txt: 4 poses for 5 scans") as e:
        open_dataset(bag, groundtruth=tmp_path / "four.txt")
    assert e.value.code == "POSES_MISMATCH"


def test_topic_choice(tmp_path):
    a, b = known_clouds(3, seed=1), known_clouds(4, seed=2)
    bag = write_bag(tmp_path / "two", {"/a": stream(a), "/b": stream(b)}, other_topic=True)
    with pytest.raises(FieldlocError, match="several sensor_msgs/msg/PointCloud2 topics, name one: /a, /b") as e:
        open_dataset(bag)
    assert e.value.code == "BAG_TOPIC"
    ds = open_dataset(bag, topic="/b")
    assert len(ds) == 4 and np.array_equal(ds.scan(2), b[2]) and ds.name(0).endswith(":/b#0")
    assert ds.cache_key != open_dataset(bag, topic="/a").cache_key  # a map of /b is not one of /a
    for topic, what in (("/nope", "does not exist"), ("/chatter", "is std_msgs/msg/String")):
        with pytest.raises(FieldlocError, match=f"topic {topic} {what}; .* topics: /a, /b") as e:
            open_dataset(bag, topic=topic)
        assert e.value.code == "BAG_TOPIC"
    with pytest.raises(FieldlocError, match="apply to bags only") as e:
        open_dataset(tmp_path, topic="/a")
    assert e.value.code == "DATASET_OPTION"


def test_damaged_bags(tmp_path):
    clouds = known_clouds()
    ros1 = write_bag(tmp_path / "run.bag", {"/points": stream(clouds)}, ros1=True)
    ros2 = write_bag(tmp_path / "m", {"/points": stream(clouds)}, storage=StoragePlugin.MCAP) / "m.mcap"
    for good in (ros1, ros2):
        data = good.read_bytes()
        cut = tmp_path / f"cut{good.suffix}"
        cut.write_bytes(data[: len(data) // 2])
        with pytest.raises(FieldlocError, match=f"{cut}: unreadable bag") as e:
            open_dataset(cut)
        assert e.value.code == "BAG_INVALID"
    with pytest.raises(FieldlocError, match="missing.bag: no such bag file") as e:
        open_dataset(tmp_path / "missing.bag")
    assert e.value.code == "BAG_INVALID"
    broken = tmp_path / "broken"
    shutil.copytree(tmp_path / "m", broken)
    (broken / "metadata.yaml").write_text("rosbag2_bagfile_information: {version: 9}\n")
    with pytest.raises(FieldlocError, match="broken: unreadable bag") as e:
        open_dataset(broken)
    assert e.value.code == "BAG_INVALID"


def test_undecodable_clouds_name_the_scan(tmp_path):
    bag = tmp_path / "bad"
    with Writer2(bag, version=9) as writer:
        connection = writer.add_connection("/points", PC2, typestore=ROS2)
        short = cloud_msg(ROS2, STAMPS[0], known_clouds(1)[0])
        short.width += 10  # data holds 10 points fewer than width says
        flat = cloud_msg(ROS2, STAMPS[1], known_clouds(1)[0])
        flat.fields = flat.fields[:2]  # x, y only
        for k, msg in enumerate((short, flat)):
            writer.write(connection, k + 1, ROS2.serialize_cdr(msg, PC2))
    ds = open_dataset(bag)
    with pytest.raises(FieldlocError, match=r"bad:/points#0: undecodable PointCloud2") as e:
        ds.scan(0)
    assert e.value.code == "BAG_INVALID"
    with pytest.raises(FieldlocError, match=r"bad:/points#1: PointCloud2 fields \['x', 'y'\], expected x, y and z"):
        ds.scan_times(1)


def test_map_from_a_bag_with_groundtruth(tmp_path):
    """Scans of three planes seen from known poses: the map of the even scans puts every point back on a plane."""
    world = plane_points(500).astype(np.float64)
    poses = [pose_from_xyzrpy(1.0 + 0.5 * k, 2.0 - 0.3 * k, 0.2, 0.0, 0.0, 15.0 * k) for k in range(5)]
    clouds = [transform_points(inverse(T), world).astype(np.float32) for T in poses]
    bag = write_bag(tmp_path / "bag", {"/points": stream(clouds)})
    (tmp_path / "gt.tum").write_text("".join(tum_line(s, T) + "\n" for s, T in zip(STAMPS, poses)))
    ds = open_dataset(bag, groundtruth=tmp_path / "gt.tum")
    points = dataset_map(ds, range(0, len(ds), 2), 0.2, 0.0, 100.0, progress=False)
    assert len(points) > 1000
    assert np.abs(points).min(axis=1).max() < 0.2  # on x=0, y=0 or z=0 to within a voxel: T_world_lidar applied


@pytest.mark.skipif(not (KITTI / "poses.txt").is_file(), reason="needs ../shared/data/kitti00-keyframes")
def test_real_kitti_scans_through_a_ros1_bag(tmp_path):
    scans = [read_points(KITTI / "scans" / f"{i:06d}.laz").astype(np.float32) for i in range(3)]
    stamps = np.loadtxt(KITTI / "times.txt")[:3]
    bag = write_bag(tmp_path / "kitti.bag", {"/velodyne_points": stream(scans, stamps)}, ros1=True)
    (tmp_path / "poses.txt").write_text("\n".join((KITTI / "poses.txt").read_text().splitlines()[:3]) + "\n")
    ds = open_dataset(bag, groundtruth=tmp_path / "poses.txt")
    assert all(np.array_equal(ds.scan(i), scans[i]) for i in (2, 0, 1))
    assert np.allclose([ds.stamp(i) for i in range(3)], stamps, atol=1e-6)
    points = dataset_map(ds, range(0, 3, 2), 0.2, 1.5, 80.0, progress=False)
    assert len(points) > 10000
