"""Road geometry for the driving stand-ins: a chain of straight and circular lanes.

Coordinates follow highway-env (and its renderer): x to the right, **y down**, heading measured from
+x towards +y. So a heading that increases is a *right* turn as seen in the rendering, a positive
lateral offset is to the driver's right, and a positive curvature is a right-hand bend.

A `Track` is built from a list of segments, each ``("straight", length)`` or
``("arc", radius, angle_deg, "right" | "left")``, chained from a start pose. It keeps two views of the
same geometry:

* ``Track.lanes`` - highway-env `StraightLane` / `CircularLane` objects (for `RoadNetwork`, rendering
  and cross-checks), and
* ``Track.fast`` - one plain tuple of Python floats per lane, read by the environments' hot loop
  (`local_coordinates` below), because highway-env's per-lane numpy calls cost microseconds each.
  Layout: ``(STRAIGHT, length, 0.0, x0, y0, cos h, sin h, h)`` or
  ``(ARC, length, curvature, cx, cy, radius, direction, start_phase, mid_phase)``; fields 1 and 2
  (length, signed curvature) are common to both kinds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from highway_env.road.lane import CircularLane, LineType, StraightLane
from highway_env.road.road import RoadNetwork

TWO_PI = 2.0 * math.pi
HALF_PI = 0.5 * math.pi

STRAIGHT = 0
ARC = 1

# The figure-eight loop (CARLA Town04's highway, simplified). Right lobe clockwise, left lobe
# counter-clockwise; the long straight after the tight turn crosses the start straight at the start.
FIGURE_EIGHT: tuple[tuple, ...] = (
    ("straight", 100.0),
    ("arc", 80.0, 90.0, "right"),
    ("straight", 100.0),
    ("arc", 80.0, 90.0, "right"),
    ("straight", 50.0),
    ("arc", 50.0, 90.0, "right"),  # the tight turn
    ("straight", 360.0),  # through the crossing (at the start point)
    ("arc", 80.0, 90.0, "left"),
    ("straight", 120.0),
    ("arc", 80.0, 90.0, "left"),
    ("straight", 70.0),
    ("arc", 80.0, 90.0, "left"),
    ("straight", 200.0),  # back to the start
)

# Cruise control: one straight road (CARLA Town06's long straight, simplified).
CRUISE_ROAD_LENGTH = 900.0


def wrap_to_pi(a: float) -> float:
    """Angle in [-pi, pi)."""
    return (a + math.pi) % TWO_PI - math.pi


def local_coordinates(f: tuple, x: float, y: float) -> tuple[float, float]:
    """(longitudinal s, lateral r) of world point (x, y) on fast lane `f` (see `Track.fast`).

    Matches highway-env's ``lane.local_coordinates`` (r > 0 to the right of the driving direction).
    """
    if f[0] == STRAIGHT:
        # (STRAIGHT, length, curvature=0, x0, y0, cos, sin, heading)
        dx = x - f[3]
        dy = y - f[4]
        return dx * f[5] + dy * f[6], dy * f[5] - dx * f[6]
    # (ARC, length, curvature, cx, cy, radius, direction, start_phase, mid_phase)
    dx = x - f[3]
    dy = y - f[4]
    d = f[6]
    rel = (math.atan2(dy, dx) - f[8] + math.pi) % TWO_PI - math.pi + (f[8] - f[7])
    return d * rel * f[5], d * (f[5] - math.hypot(dx, dy))


def lane_heading(f: tuple, s: float) -> float:
    """Heading of fast lane `f` at longitudinal coordinate s."""
    if f[0] == STRAIGHT:
        return f[7]
    d = f[6]
    return f[7] + d * s / f[5] + d * HALF_PI


def lane_position(f: tuple, s: float, r: float = 0.0) -> tuple[float, float]:
    """World position of lane coordinates (s, r) on fast lane `f`."""
    if f[0] == STRAIGHT:
        return f[3] + s * f[5] - r * f[6], f[4] + s * f[6] + r * f[5]
    d = f[6]
    phi = f[7] + d * s / f[5]
    rad = f[5] - d * r
    return f[3] + rad * math.cos(phi), f[4] + rad * math.sin(phi)


@dataclass
class Track:
    """A chain of lanes; `closed` loops back from the last lane to the first."""

    segments: tuple
    width: float = 3.5
    closed: bool = True
    start: tuple[float, float, float] = (0.0, 0.0, 0.0)  # x, y, heading
    lanes: list = field(default_factory=list, init=False)
    fast: list = field(default_factory=list, init=False)
    offsets: list = field(default_factory=list, init=False)  # cumulative start distance of each lane
    length: float = field(default=0.0, init=False)
    end_pose: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0), init=False)

    def __post_init__(self) -> None:
        x, y, h = self.start
        total = 0.0
        # solid edges; CONTINUOUS (short segments) follows arcs, CONTINUOUS_LINE is one chord
        straight_lines = (LineType.CONTINUOUS_LINE, LineType.CONTINUOUS_LINE)
        arc_lines = (LineType.CONTINUOUS, LineType.CONTINUOUS)
        for seg in self.segments:
            if seg[0] == "straight":
                length = float(seg[1])
                c, s_ = math.cos(h), math.sin(h)
                x1, y1 = x + length * c, y + length * s_
                lane = StraightLane([x, y], [x1, y1], width=self.width, line_types=straight_lines)
                f = (STRAIGHT, length, 0.0, x, y, c, s_, h)
                x, y = x1, y1
            elif seg[0] == "arc":
                radius, angle, side = float(seg[1]), math.radians(float(seg[2])), seg[3]
                if not 0.0 < angle <= math.pi + 1e-9:
                    raise ValueError(f"arc angle must be in (0, 180] degrees, got {seg[2]}")
                if side not in ("right", "left"):
                    raise ValueError(f"arc side must be 'right' or 'left', got {side!r}")
                d = 1.0 if side == "right" else -1.0
                # centre lies to the right (d=1) or left (d=-1); lateral unit vector is (-sin h, cos h)
                cx, cy = x - d * radius * math.sin(h), y + d * radius * math.cos(h)
                phi0 = math.atan2(y - cy, x - cx)
                phi1 = phi0 + d * angle
                lane = CircularLane(
                    [cx, cy], radius, phi0, phi1, clockwise=d > 0, width=self.width, line_types=arc_lines
                )
                length = radius * angle
                f = (ARC, length, d / radius, cx, cy, radius, d, phi0, phi0 + 0.5 * d * angle)
                x, y = cx + radius * math.cos(phi1), cy + radius * math.sin(phi1)
                h = h + d * angle
            else:
                raise ValueError(f"unknown segment {seg!r}")
            self.lanes.append(lane)
            self.fast.append(f)
            self.offsets.append(total)
            total += length
        self.length = total
        self.end_pose = (x, y, wrap_to_pi(h))
        if self.closed:
            gap = math.hypot(x - self.start[0], y - self.start[1])
            dh = abs(wrap_to_pi(h - self.start[2]))
            if gap > 1e-6 or dh > 1e-9:
                raise ValueError(f"closed track does not close: end is {gap:.3g} m / {dh:.3g} rad off")

    def network(self) -> RoadNetwork:
        """A highway-env RoadNetwork with nodes "0", "1", ... (lane i runs from node i to node i+1)."""
        net = RoadNetwork()
        n = len(self.lanes)
        for i, lane in enumerate(self.lanes):
            j = (i + 1) % n if self.closed else i + 1
            net.add_lane(str(i), str(j), lane)
        return net

    def lane_index(self, i: int) -> tuple[str, str, int]:
        n = len(self.lanes)
        return (str(i), str((i + 1) % n if self.closed else i + 1), 0)

    def locate(self, distance: float) -> tuple[int, float]:
        """(lane index, s on that lane) of a distance along the route (wrapped on closed tracks)."""
        if self.closed:
            distance %= self.length
        distance = min(max(distance, 0.0), self.length)
        i = 0
        while i + 1 < len(self.fast) and distance >= self.offsets[i + 1]:
            i += 1
        return i, distance - self.offsets[i]

    def curvature_at(self, distance: float) -> float:
        i, _ = self.locate(distance)
        return self.fast[i][2]

    def pose_at(self, distance: float, lateral: float = 0.0) -> tuple[float, float, float]:
        """World (x, y, heading) of a point `distance` along the route and `lateral` to the right."""
        i, s = self.locate(distance)
        x, y = lane_position(self.fast[i], s, lateral)
        return x, y, lane_heading(self.fast[i], s)

    def polyline(self, lateral: float = 0.0, step: float = 2.0) -> tuple[list[float], list[float]]:
        """Points along the route at a lateral offset (for plots)."""
        xs, ys = [], []
        for f in self.fast:
            length = f[1]
            n = max(2, int(math.ceil(length / step)) + 1)
            for k in range(n):
                x, y = lane_position(f, length * k / (n - 1), lateral)
                xs.append(x)
                ys.append(y)
        return xs, ys


def figure_eight(width: float = 3.5) -> Track:
    return Track(FIGURE_EIGHT, width=width, closed=True)


def cruise_road(length: float = CRUISE_ROAD_LENGTH, width: float = 3.5) -> Track:
    return Track((("straight", length),), width=width, closed=False)
