"""The engine's codes and layouts, in plain Python (no numba): a car's status codes and the
layout of its observation vector.

Status codes (``Cars.status``, int8):
    0 in play, 1 goal, 2 collision, 3 off road, 4 deadlock, 5 timeout,
    6 absent (left out of a solo episode), 7 pending (not yet entered: start delay).
A car that reached its goal leaves the road (no longer a body, invisible to sensors). A car
that crashed or left the road stops where it is and stays a body: an obstacle for the rest.

The kernels read these as numba globals (compile-time constants); ``sim.kernels`` re-exports
every name here.
"""

from __future__ import annotations

IN_PLAY, GOAL, COLLISION, OFFROAD, DEADLOCK, TIMEOUT, ABSENT, PENDING = range(8)
OUTCOME_NAMES = ("none", "goal", "collision", "offroad", "deadlock", "timeout", "absent", "none")
"""The outcome name of each status code (an agent still in play or pending: "none")."""
ENDED = (GOAL, COLLISION, OFFROAD, DEADLOCK, TIMEOUT)
"""The codes of a car whose episode ended, in the order every table and count lists them."""
OUTCOMES = tuple(OUTCOME_NAMES[c] for c in ENDED)
"""Their names: goal, collision, offroad, deadlock, timeout (the tables' ``outcome``)."""

# the observation of a car, in this order: lidar rays, ego features, route points (x, y),
# nearest cars, obstacle zones
EGO_FEATURES = 10
CAR_FEATURES = 7
ZONE_FEATURES = 4
ZONE_FAR = 3.0  # a distance feature beyond this many lidar ranges reads as this


def obs_size(rays: int, route_points: int, nearest: int, zones: int = 0) -> int:
    return rays + EGO_FEATURES + 2 * route_points + CAR_FEATURES * nearest + ZONE_FEATURES * zones
