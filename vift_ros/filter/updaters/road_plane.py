"""The road plane's metric speed (:mod:`vift_ros.vision.road_plane`): a forward speed measurement with its own
standard deviation, rejected where its NIS exceeds the gate the measurement carries."""
from __future__ import annotations

from vift_ros.filter.state import FilterState
from vift_ros.filter.updaters.speed import update_speed

RoadPlaneSpeed = tuple[float, float, 'float | None']  # (speed m/s, std m/s, NIS gate or None)


def update_road_plane(state: FilterState, measured: RoadPlaneSpeed) -> float:
    """Apply ``(speed, std, gate)`` as a metric (unscaled) forward speed; returns the NIS."""
    speed, sigma, gate = measured
    return update_speed(state, speed, sigma, gate=gate, cue='road_plane')


__all__ = ['RoadPlaneSpeed', 'update_road_plane']
