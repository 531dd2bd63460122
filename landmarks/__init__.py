"""fieldloc.landmarks: landmark maps and observations, the detection model, association, triangulation, the GTSAM
smoother and the fused tracker, calibration of motion and sighting noise."""

from .detection import (
                        Association,
                        landmark_detection_model,
                        landmark_detection_model_vec,
                        mahalanobis_associate,
                        mahalanobis_associate_many,
                        mahalanobis_distances,
                        predict_range_bearing,
                        range_bearing_jacobian,
)
from .fused import FusedLocalizer, make_tracker
from .landmark_map import LandmarkMap, load_landmark_map
from .observations import LandmarkMessage, Observation, load_observations, parse_landmark_message
from .smoother import Fusion, planar
from .triangulation import triangulate_bearings, triangulate_distances

__all__ = ["Association", "landmark_detection_model", "landmark_detection_model_vec", "mahalanobis_associate",
           "mahalanobis_associate_many", "mahalanobis_distances", "predict_range_bearing", "range_bearing_jacobian",
           "FusedLocalizer", "make_tracker", "Fusion", "planar", "LandmarkMap", "load_landmark_map",
           "LandmarkMessage", "Observation", "load_observations", "parse_landmark_message", "triangulate_bearings",
           "triangulate_distances"]
