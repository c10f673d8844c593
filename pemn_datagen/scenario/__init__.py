"""The narrow-road scenario: a road map (``map``: centreline, edges, obstacles, spawns) and
its sampler from a level's distributions and a 64-bit seed (``sampler``, numba), shared by
``sample_map`` and the engine's auto-reset."""

from .map import (  # noqa: F401
    RoadMap,
    box_corners,
    project_polyline,
    sample_map,
)
