"""What an offline run localises: the scans selected from a dataset and the initial pose, given as
"x y z roll pitch yaw" (metres, degrees; R = Rz(yaw) Ry(pitch) Rx(roll), the protocol's) or the ground truth's."""

from typing import Sequence

import numpy as np

from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.se3 import parse_initial_pose


def select_scans(ds, every: int, offset: int) -> list[int]:
    """The dataset's scans offset, offset + every, ...; DATASET_EMPTY when that is none."""
    selected = list(range(offset, len(ds), every))
    if not selected:
        raise FieldlocError(Code.DATASET_EMPTY, f"{ds.root}: no scans selected (offset {offset}, every {every})")
    return selected


def initial_pose(ds, selected: list[int], pose: str | Sequence[float] | None) -> np.ndarray:
    """The run's first pose: `pose` ("x y z roll pitch yaw", m and deg) when given, else the first selected scan's
    ground truth; INITIAL_POSE_MISSING without either."""
    if pose is not None:
        return parse_initial_pose(pose)
    if ds.poses is not None:
        return ds.poses[selected[0]]
    raise FieldlocError(Code.INITIAL_POSE_MISSING, f"{ds.root}: no ground truth (poses.txt, --groundtruth); "
                                                "give --initial-pose")
