"""The local shape of the map around each map point, from the covariance of its neighbours: a plane (its normal),
a line (its direction) or a point (scattered, too few neighbours), so the field can measure distance to the
surface the points sample, not to the samples."""

import numpy as np

from .config import FieldConfig
from .o3d import o3d

POINT, LINE, PLANE = 0, 1, 2


def surface_shapes(map_points: np.ndarray, config: FieldConfig) -> tuple[np.ndarray, np.ndarray]:
    """Shape kind (M,) int8 (POINT, LINE, PLANE) and unit axis (M, 3) float64 of map points (M, 3): the normal of a
    plane, the direction of a line, zero for a point. Neighbours: up to surface_neighbours within surface_search m.

    With sorted eigenvalues l0 <= l1 <= l2 of the neighbours' covariance, a plane is thin (sqrt(l0 / l1) below
    surface_flatness) and a line narrow (sqrt(l1 / l2) below it); a point with fewer than 3 neighbours has an
    isotropic covariance (open3d's), so it is a point."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(map_points, dtype=np.float64)))
    search = o3d.geometry.KDTreeSearchParamHybrid(radius=config.surface_search, max_nn=config.surface_neighbours)
    cloud.estimate_covariances(search)
    cov = np.asarray(cloud.covariances)
    lam, vec = np.linalg.eigh(cov)
    lam = np.maximum(lam, 0.0)
    flat = config.surface_flatness**2
    line = lam[:, 1] < flat * lam[:, 2]
    plane = ~line & (lam[:, 0] < flat * lam[:, 1])
    kind = np.full(len(cov), POINT, dtype=np.int8)
    kind[plane], kind[line] = PLANE, LINE
    axis = np.zeros((len(cov), 3))
    axis[plane] = vec[plane, :, 0]
    axis[line] = vec[line, :, 2]
    return kind, axis
