"""What the server derives from its map: the `<prefix>/map/info` reply and the view's map replies (service.debug)."""

import numpy as np

from fieldloc.landmarks.landmark_map import load_landmark_map
from fieldloc.matching.field import LikelihoodField
from fieldloc.service.config import Config
from fieldloc.service.transport.codecs import encode_json, encode_scan


def map_info(points_map: np.ndarray, field: LikelihoodField) -> dict:
    """The `<prefix>/map/info` reply: point count, bounds (m, map frame), finest field resolution, frame id."""
    return {"frame_id": "map", "points": int(len(points_map)),
            "bounds": {"min": points_map.min(axis=0).tolist(), "max": points_map.max(axis=0).tolist()},
            "voxel_size": field.levels[-1].resolution, "field_resolutions": [g.resolution for g in field.levels],
            "field_bytes": int(field.nbytes)}


def debug_replies(points_map: np.ndarray | None, config: Config) -> dict[str, bytes]:
    """With service.debug, the view's map replies: `cloud`, the map's points (a stride to service.debug_map_points at
    most) as PointCloud2 CDR in the map frame, and `landmarks`, JSON {"ids", "positions"} of the landmark map when
    fusion has one."""
    replies = {}
    if points_map is not None:
        stride = -(-len(points_map) // config.service.debug_map_points)
        replies["cloud"] = encode_scan(points_map[::stride], 0.0, frame_id="map")
    if config.fusion.enabled and config.landmarks.map:
        lm = load_landmark_map(config.landmarks.map)
        replies["landmarks"] = encode_json({"ids": list(lm.ids), "positions": lm.positions.tolist()})
    return replies
