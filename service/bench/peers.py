"""The registration libraries fieldloc is benchmarked against, each with the same fair setup.

Protocol (../shared/data/kitti00-keyframes/README.md, "Peers"): 1.0 m maximum correspondence distance,
30 iterations, the query voxel-downsampled at 0.5 m, map normals/covariances from its neighbours computed
once in `prepare_map`, 2 threads. Every other setting is the library's own default.
"""

from __future__ import annotations

import importlib
from typing import Protocol

import numpy as np

from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError

MAX_CORRESPONDENCE_DISTANCE = 1.0  # m
MAX_ITERATIONS = 30
QUERY_VOXEL = 0.5  # m
VGICP_VOXEL = 1.0  # m
NUM_NEIGHBORS = 20  # neighbours for normals / covariances, map and query alike

PEER_NAMES = ("open3d_icp", "open3d_gicp", "small_gicp", "small_vgicp")


class Peer(Protocol):
    """A registration library: build map structures once, preprocess a scan, register it."""

    name: str

    def prepare_map(self, map_points: np.ndarray) -> None:
        """Build the map's search structures (KD-tree, normals, covariances, voxel map) once."""
        ...

    def preprocess(self, points_lidar: np.ndarray) -> object:
        """Turn a raw (N,3) scan into the library's query (0.5 m voxels, normals/covariances)."""
        ...

    def register(self, query: object, T_map_lidar_init: np.ndarray) -> np.ndarray:
        """The registration call alone: refine T_map_lidar_init, return T_map_lidar (4x4 float64)."""
        ...


def _as_pose(T: np.ndarray) -> np.ndarray:
    T = np.ascontiguousarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"pose must be 4x4, got {T.shape}")
    return T


def _as_points(points: np.ndarray) -> np.ndarray:
    points = np.ascontiguousarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {points.shape}")
    return points


class _Open3dPeer:
    """Shared Open3D plumbing; the map KD-tree is rebuilt by Open3D inside every registration call."""

    name = "open3d"

    def __init__(self) -> None:
        from fieldloc.matching.o3d import o3d

        self._o3d = o3d
        self._reg = o3d.pipelines.registration
        self._map = None

    def _cloud(self, points: np.ndarray):
        return self._o3d.geometry.PointCloud(self._o3d.utility.Vector3dVector(_as_points(points)))

    def _knn(self):
        return self._o3d.geometry.KDTreeSearchParamKNN(knn=NUM_NEIGHBORS)

    def _criteria(self):
        return self._reg.ICPConvergenceCriteria(max_iteration=MAX_ITERATIONS)

    def _target(self):
        if self._map is None:
            raise RuntimeError(f"{self.name}: prepare_map must be called before register")
        return self._map


class Open3dIcp(_Open3dPeer):
    """Open3D point-to-plane ICP (registration_icp), map normals estimated once from neighbours."""

    name = "open3d_icp"

    def prepare_map(self, map_points: np.ndarray) -> None:
        cloud = self._cloud(map_points)
        cloud.estimate_normals(self._knn())
        self._map = cloud

    def preprocess(self, points_lidar: np.ndarray) -> object:
        # Point-to-plane uses only the target's (map's) normals, so the query needs no normals.
        return self._cloud(points_lidar).voxel_down_sample(QUERY_VOXEL)

    def register(self, query: object, T_map_lidar_init: np.ndarray) -> np.ndarray:
        result = self._reg.registration_icp(
            query,
            self._target(),
            MAX_CORRESPONDENCE_DISTANCE,
            _as_pose(T_map_lidar_init),
            self._reg.TransformationEstimationPointToPlane(),
            self._criteria(),
        )
        return np.array(result.transformation, dtype=np.float64)


class Open3dGicp(_Open3dPeer):
    """Open3D generalized ICP (registration_generalized_icp), map covariances estimated once."""

    name = "open3d_gicp"

    def prepare_map(self, map_points: np.ndarray) -> None:
        cloud = self._cloud(map_points)
        cloud.estimate_covariances(self._knn())
        self._map = cloud

    def preprocess(self, points_lidar: np.ndarray) -> object:
        cloud = self._cloud(points_lidar).voxel_down_sample(QUERY_VOXEL)
        cloud.estimate_covariances(self._knn())
        return cloud

    def register(self, query: object, T_map_lidar_init: np.ndarray) -> np.ndarray:
        result = self._reg.registration_generalized_icp(
            query,
            self._target(),
            MAX_CORRESPONDENCE_DISTANCE,
            _as_pose(T_map_lidar_init),
            self._reg.TransformationEstimationForGeneralizedICP(),
            self._criteria(),
        )
        return np.array(result.transformation, dtype=np.float64)


class _SmallGicpPeer:
    """Shared small_gicp plumbing: the query is a PointCloud with normals and covariances."""

    name = "small_gicp"

    def __init__(self, threads: int = 2) -> None:
        import small_gicp

        self._sg = small_gicp
        self._threads = threads

    def _map_cloud(self, map_points: np.ndarray):
        cloud = self._sg.PointCloud(_as_points(map_points))
        tree = self._sg.KdTree(cloud, num_threads=self._threads)
        self._sg.estimate_covariances(cloud, tree, num_neighbors=NUM_NEIGHBORS, num_threads=self._threads)
        return cloud, tree

    def preprocess(self, points_lidar: np.ndarray) -> object:
        cloud, _tree = self._sg.preprocess_points(
            _as_points(points_lidar),
            downsampling_resolution=QUERY_VOXEL,
            num_neighbors=NUM_NEIGHBORS,
            num_threads=self._threads,
        )
        return cloud


class SmallGicp(_SmallGicpPeer):
    """small_gicp GICP against a map KdTree (with covariances) built once."""

    name = "small_gicp"

    def __init__(self, threads: int = 2) -> None:
        super().__init__(threads)
        self._map = None
        self._tree = None

    def prepare_map(self, map_points: np.ndarray) -> None:
        self._map, self._tree = self._map_cloud(map_points)

    def register(self, query: object, T_map_lidar_init: np.ndarray) -> np.ndarray:
        if self._map is None:
            raise RuntimeError(f"{self.name}: prepare_map must be called before register")
        result = self._sg.align(
            self._map,
            query,
            self._tree,
            init_T_target_source=_as_pose(T_map_lidar_init),
            registration_type="GICP",
            max_correspondence_distance=MAX_CORRESPONDENCE_DISTANCE,
            num_threads=self._threads,
            max_iterations=MAX_ITERATIONS,
        )
        return np.array(result.T_target_source, dtype=np.float64)


class SmallVgicp(_SmallGicpPeer):
    """small_gicp VGICP against a GaussianVoxelMap of 1.0 m voxels built once."""

    name = "small_vgicp"

    def __init__(self, threads: int = 2) -> None:
        super().__init__(threads)
        self._voxelmap = None

    def prepare_map(self, map_points: np.ndarray) -> None:
        cloud, _tree = self._map_cloud(map_points)
        voxelmap = self._sg.GaussianVoxelMap(VGICP_VOXEL)
        voxelmap.insert(cloud)
        self._voxelmap = voxelmap

    def register(self, query: object, T_map_lidar_init: np.ndarray) -> np.ndarray:
        if self._voxelmap is None:
            raise RuntimeError(f"{self.name}: prepare_map must be called before register")
        result = self._sg.align(
            self._voxelmap,
            query,
            init_T_target_source=_as_pose(T_map_lidar_init),
            max_correspondence_distance=MAX_CORRESPONDENCE_DISTANCE,
            num_threads=self._threads,
            max_iterations=MAX_ITERATIONS,
        )
        return np.array(result.T_target_source, dtype=np.float64)


_O3D_MODULE = "fieldloc.matching.o3d"
_MODULES = {
    "open3d_icp": _O3D_MODULE,
    "open3d_gicp": _O3D_MODULE,
    "small_gicp": "small_gicp",
    "small_vgicp": "small_gicp",
}
_CLASSES = {"open3d_icp": Open3dIcp, "open3d_gicp": Open3dGicp, "small_gicp": SmallGicp, "small_vgicp": SmallVgicp}


def make_peers(names: list[str] | None = None, threads: int = 2) -> tuple[list[Peer], dict[str, str]]:
    """Peers by name (default all available) and {name: reason} for those skipped (not installed).

    Open3D's thread limit is process-wide: it is set to `threads` when an Open3D peer is made.
    """
    names = list(PEER_NAMES) if names is None else list(names)
    unknown = [n for n in names if n not in _CLASSES]
    if unknown:
        raise FieldlocError(Code.PEER_UNKNOWN, f"--peers: unknown peer(s) {unknown}; known: {list(PEER_NAMES)}")
    peers: list[Peer] = []
    skipped: dict[str, str] = {}
    for name in names:
        module = _MODULES[name]
        try:
            mod = importlib.import_module(module)
        except ImportError as exc:
            package = "open3d" if module == _O3D_MODULE else module
            skipped[name] = f"{package} not installed ({exc})"
            continue
        if module == _O3D_MODULE:
            set_max_threads = getattr(mod.o3d.utility, "set_max_threads", None)
            if set_max_threads is not None:  # open3d >= 0.19; older versions use all cores
                set_max_threads(threads)
            peers.append(_CLASSES[name]())
        else:
            peers.append(_CLASSES[name](threads))
    return peers, skipped
