"""Landmark observations: range, bearing (azimuth) and optional elevation in the robot's base frame, with sigmas.

One message holds the sightings of one instant. A message that is not the documented shape is refused whole
(LANDMARKS_INVALID); inside a good message, each bad observation (NaN, negative range, non-positive sigma) is
rejected alone with its reason and the others are kept. Files: CSV with a header naming the columns
`stamp, id, range, bearing` and optionally `elevation, sigma_range, sigma_bearing, sigma_elevation`.
"""

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError

_OPTIONAL = ("elevation", "sigma_range", "sigma_bearing", "sigma_elevation")


@dataclass(frozen=True)
class Observation:
    """One sighting: landmark id (None: unknown, to associate), range m, bearing rad (CCW from x forward),
    elevation rad (up positive) or None; a sigma left None takes the config's default."""

    id: str | None
    range: float
    bearing: float
    elevation: float | None = None
    sigma_range: float | None = None
    sigma_bearing: float | None = None
    sigma_elevation: float | None = None


@dataclass
class LandmarkMessage:
    """The observations of one stamp, and the ones rejected while reading it as (code, message)."""

    stamp: float
    observations: list[Observation]
    rejected: list[tuple[str, str]] = field(default_factory=list)


def _number(value, what: str, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise FieldlocError(Code.LANDMARKS_INVALID, f"{name}: {what} must be a number, got {value!r}")
    return float(value)


def observation_from_dict(obs: dict, name: str) -> Observation:
    """An Observation from its JSON object; a bad value is an OBSERVATION_INVALID error naming it."""
    if not isinstance(obs, dict):
        raise FieldlocError(Code.OBSERVATION_INVALID, f"{name}: an observation must be an object, got {obs!r}")
    unknown = set(obs) - {"id", "range", "bearing", *_OPTIONAL}
    if unknown:
        raise FieldlocError(Code.OBSERVATION_INVALID, f"{name}: unknown key {sorted(unknown)[0]!r}")
    ident = obs.get("id")
    if ident is not None and not isinstance(ident, (str, int)) or isinstance(ident, bool):
        raise FieldlocError(Code.OBSERVATION_INVALID, f"{name}: id must be a string or null, got {ident!r}")
    try:
        values = {k: _number(obs[k], k, name) for k in ("range", "bearing")}
        values |= {k: _number(obs[k], k, name) for k in _OPTIONAL if obs.get(k) is not None}
    except KeyError as e:
        raise FieldlocError(Code.OBSERVATION_INVALID, f"{name}: missing {e.args[0]!r}") from None
    except FieldlocError as e:
        raise FieldlocError(Code.OBSERVATION_INVALID, e.message) from None
    for k, v in values.items():
        if not math.isfinite(v):
            raise FieldlocError(Code.OBSERVATION_INVALID, f"{name}: {k} is {v}")
    if values["range"] < 0:
        raise FieldlocError(Code.OBSERVATION_INVALID, f"{name}: negative range {values['range']} m")
    for k in ("sigma_range", "sigma_bearing", "sigma_elevation"):
        if k in values and values[k] <= 0:
            raise FieldlocError(Code.OBSERVATION_INVALID, f"{name}: {k} must be > 0, got {values[k]}")
    return Observation(None if ident is None else str(ident), **values)


def parse_landmark_message(payload: dict, name: str) -> LandmarkMessage:
    """{"stamp": s, "observations": [{"id", "range", "bearing", ...}]} -> LandmarkMessage (bad ones rejected)."""
    if not isinstance(payload, dict) or set(payload) - {"stamp", "observations"}:
        raise FieldlocError(Code.LANDMARKS_INVALID, f"{name}: expected an object with 'stamp' and 'observations'")
    if "stamp" not in payload or not isinstance(payload.get("observations"), list):
        raise FieldlocError(Code.LANDMARKS_INVALID, f"{name}: needs 'stamp' (s) and 'observations' (a list)")
    stamp = _number(payload["stamp"], "stamp", name)
    if not math.isfinite(stamp):
        raise FieldlocError(Code.LANDMARKS_INVALID, f"{name}: stamp is {stamp}")
    message = LandmarkMessage(stamp, [])
    for k, obs in enumerate(payload["observations"]):
        try:
            message.observations.append(observation_from_dict(obs, f"{name}: observation {k}"))
        except FieldlocError as e:
            message.rejected.append((e.code, e.message))
    return message


def load_observations(path: str | Path) -> list[LandmarkMessage]:
    """A CSV of sightings -> one message per stamp, in file order; rows out of time order are rejected."""
    path = Path(path)
    try:
        rows = list(csv.DictReader(path.read_text().splitlines()))
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise FieldlocError(Code.LANDMARKS_INVALID, f"{path}: cannot read ({e})") from None
    messages: list[LandmarkMessage] = []
    for line, row in enumerate(rows, start=2):
        name = f"{path}:{line}"
        if None in row or not {"stamp", "range", "bearing"} <= set(row):
            raise FieldlocError(Code.LANDMARKS_INVALID, f"{name}: needs columns stamp, range, bearing (and id)")
        try:
            stamp = float(row["stamp"])
            values = {k: float(v) for k, v in row.items() if k not in ("stamp", "id") and v not in ("", None)}
        except ValueError as e:
            raise FieldlocError(Code.LANDMARKS_INVALID, f"{name}: {e}") from None
        if not math.isfinite(stamp):
            raise FieldlocError(Code.LANDMARKS_INVALID, f"{name}: stamp is {stamp}")
        if not messages or stamp > messages[-1].stamp:
            messages.append(LandmarkMessage(stamp, []))
        current = messages[-1]
        if stamp < current.stamp:
            current.rejected.append((Code.OUT_OF_ORDER, f"{name}: stamp {stamp} before {current.stamp}"))
            continue
        try:
            current.observations.append(observation_from_dict({"id": row.get("id") or None, **values}, name))
        except FieldlocError as e:
            current.rejected.append((e.code, e.message))
    return messages
