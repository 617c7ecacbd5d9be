"""Fields estimated from observed pedestrians: tracks read and checked
(:mod:`core.estimate.tracks`), a static field fitted to them, and a field over time fitted
slice by slice (:mod:`core.estimate.timed`)."""

from core.estimate.timed import TimeEstimate, estimate_over_time
from core.estimate.tracks import (
    Estimate,
    TrackError,
    Tracks,
    estimate_field,
    make_tracks,
    read_csv,
    read_frames,
    tracks_from_records,
)

__all__ = ["Estimate", "TimeEstimate", "TrackError", "Tracks", "estimate_field",
           "estimate_over_time", "make_tracks", "read_csv", "read_frames",
           "tracks_from_records"]
