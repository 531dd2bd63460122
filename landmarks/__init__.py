"""fieldloc.landmarks: the landmark detection model, data association and triangulation (the smoother follows)."""

from .detection import (Association, landmark_detection_model, landmark_detection_model_vec, mahalanobis_associate,
                        mahalanobis_associate_many, mahalanobis_distances, predict_range_bearing,
                        range_bearing_jacobian)
from .triangulation import triangulate_bearings, triangulate_distances

__all__ = ["Association", "landmark_detection_model", "landmark_detection_model_vec", "mahalanobis_associate",
           "mahalanobis_associate_many", "mahalanobis_distances", "predict_range_bearing", "range_bearing_jacobian",
           "triangulate_bearings", "triangulate_distances"]
