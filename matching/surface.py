"""The local shape of the map around each map point, from the mean and covariance of its neighbours: a plane (its
normal), a line (its direction) or a point (scattered, or too few neighbours), and a plane's point moved onto
the plane, so the field measures distance to the surface the points sample, not to the noisy samples."""

import numpy as np

from .config import FieldConfig

POINT, LINE, PLANE = 0, 1, 2
_MIN_NEIGHBOURS = 5


def surface_shapes(map_points: np.ndarray, config: FieldConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                      np.ndarray]:
    """Shape kind (M,) int8 (POINT, LINE, PLANE), unit axis (M, 3) (a plane's normal, a line's direction, zero for
    a point), anchor (M, 3) (a plane's point projected onto the plane, else the point) and spread (M,) (m², the
    variance of the neighbours across the shape: along a plane's normal, across a line, about a point) of map
    points (M, 3), map frame.

    A point's neighbours are the map points in the 3 x 3 x 3 cells of edge surface_cell around its own. With
    sorted eigenvalues l0 <= l1 <= l2 of their covariance, a plane is thin (sqrt(l0 / l1) below
    surface_flatness) and a line narrow (sqrt(l1 / l2) below it); fewer than 5 neighbours make a point, whose
    spread is that of points spread evenly over a cell."""
    points = np.asarray(map_points, dtype=np.float64)
    centre = points.mean(axis=0)
    p = points - centre
    cells = np.floor(p / config.surface_cell).astype(np.int64)
    low = cells.min(axis=0) - 1
    span = cells.max(axis=0) - low + 2
    key = lambda c: ((c[:, 0] - low[0]) * span[1] + c[:, 1] - low[1]) * span[2] + c[:, 2] - low[2]  # noqa: E731
    keys, member = np.unique(key(cells), return_inverse=True)
    # per cell: count, sum of p, sum of p p^T (upper triangle); then summed over each cell's 27 neighbours
    outer = np.stack([p[:, 0] * p[:, 0], p[:, 0] * p[:, 1], p[:, 0] * p[:, 2], p[:, 1] * p[:, 1], p[:, 1] * p[:, 2],
                      p[:, 2] * p[:, 2]], axis=1)
    values = np.concatenate([np.ones((len(p), 1)), p, outer], axis=1)
    own = np.stack([np.bincount(member, values[:, f], len(keys)) for f in range(values.shape[1])], axis=1)
    first = np.zeros(len(keys), dtype=np.int64)
    first[member] = np.arange(len(p))
    cell_of = cells[first]
    total = np.zeros_like(own)
    for offset in np.ndindex(3, 3, 3):
        k = key(cell_of + np.array(offset) - 1)
        at = np.minimum(np.searchsorted(keys, k), len(keys) - 1)
        found = keys[at] == k
        total[found] += own[at[found]]
    n = total[:, 0]
    mean = total[:, 1:4] / n[:, None]
    m2 = total[:, 4:] / n[:, None]
    cov = np.empty((len(keys), 3, 3))
    for u, (i, j) in enumerate(((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))):
        cov[:, i, j] = cov[:, j, i] = m2[:, u] - mean[:, i] * mean[:, j]
    lam, vec = np.linalg.eigh(cov)
    lam = np.maximum(lam, 0.0)
    flat = config.surface_flatness**2
    enough = n >= _MIN_NEIGHBOURS
    line = enough & (lam[:, 1] < flat * lam[:, 2])
    plane = enough & ~line & (lam[:, 0] < flat * lam[:, 1])
    cell_kind = np.full(len(keys), POINT, dtype=np.int8)
    cell_kind[plane], cell_kind[line] = PLANE, LINE
    cell_axis = np.zeros((len(keys), 3))
    cell_axis[plane] = vec[plane, :, 0]
    cell_axis[line] = vec[line, :, 2]
    cell_spread = np.where(plane, lam[:, 0], np.where(line, lam[:, 0] + lam[:, 1], lam.sum(axis=1)))
    cell_spread[~enough] = 3 * config.surface_cell**2 / 12
    kind, axis, m = cell_kind[member], cell_axis[member], mean[member]
    along = np.einsum("ij,ij->i", p - m, axis)  # zero for a point (no axis)
    # a plane's points move onto the plane (their scatter across it is noise); a line's stay (across a pole or a
    # kerb edge the points lie on its surface, not on its axis)
    anchor = p.copy()
    anchor[kind == PLANE] -= along[kind == PLANE, None] * axis[kind == PLANE]
    return kind, axis, anchor + centre, cell_spread[member]
