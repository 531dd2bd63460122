"""The robot states of the tracking state machine (recovery.py) and of the service (STALE): one string enum, whose
values are the bytes on the wire. Imports nothing."""

from enum import StrEnum


class State(StrEnum):
    """A robot's state; equal to (and JSON-encoded as) its name."""

    WAITING_FOR_POSE = "WAITING_FOR_POSE"  # no pose yet: an initial pose or a relocalisation starts the track
    TRACKING = "TRACKING"  # matches pass the checks; the pose is published as good
    LOST = "LOST"  # the last match failed the checks; tracking goes on from the prediction
    RELOCALISING = "RELOCALISING"  # searching the map, or confirming a candidate from the search
    STALE = "STALE"  # the service: no input for service.stale_after s, state freed
    # the service's own, outside the state machine
    STARTING = "starting"  # a robot whose first input is not processed yet
    REFUSED = "REFUSED"  # a robot beyond service.max_robots: no track, only this status
