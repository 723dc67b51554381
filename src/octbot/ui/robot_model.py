"""A kinematic sketch of the ABB IRB 120 holding the scanner, for the console's 3D scene.

Link dimensions from ABB's IRB 120 product specification (3HAC035960): axis 2 sits 290 mm above
the base, the upper arm (axis 2 → 3) is 270 mm, the forearm is offset 70 mm above axis 3 and reaches
302 mm to the wrist centre (axis 5), and the flange is 72 mm beyond the wrist centre. The robot
holds the scanner's orientation fixed (SPEC §1), so a position-only IK of the first three axes to
the wrist centre poses the whole chain. This is a picture, not a controller: an unreachable target
is drawn with the arm stretched toward it.

Frames: robot base frame, mm (+x toward the patient, +y lateral, +z up). The tool point is the
scanner's objective (the robot position the control loop reports); the focal point lies the working
distance beyond it along +x.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Vec = NDArray[np.float64]

SHOULDER_HEIGHT_MM = 290.0  # axis 2 above the base
UPPER_ARM_MM = 270.0  # axis 2 → axis 3
FOREARM_OFFSET_MM = 70.0  # axis 3 → forearm axis
FOREARM_MM = 302.0  # along the forearm to the wrist centre
WRIST_TO_FLANGE_MM = 72.0

# How the scanner hangs from the flange (assumed: the paper shows no drawing). The flange faces
# down and the scanner hangs below it, its objective facing +x; this keeps the wrist centre well in
# front of axis 1 over the whole workspace, away from the shoulder singularity.
SCANNER_LENGTH_MM = 140.0  # body, behind the objective along −x
SCANNER_HEIGHT_MM = 70.0
SCANNER_WIDTH_MM = 60.0
OBJECTIVE_RADIUS_MM = 25.4  # a 2 in. objective (paper §III-A)
OBJECTIVE_LENGTH_MM = 20.0
MOUNT_BACK_MM = 60.0  # the flange sits this far behind the objective ...
MOUNT_UP_MM = 80.0  # ... and this far above the optical axis


@dataclass(frozen=True)
class Link:
    """One drawn part: a box (or cylinder) of `size_mm` (length along local x), centred at
    `centre_mm`, with rotation matrix `rotation` (columns: local x, y, z in the robot frame)."""

    name: str
    centre_mm: Vec
    rotation: NDArray[np.float64]
    size_mm: tuple[float, float, float]


def _cross(a: Vec, b: Vec) -> Vec:
    # np.cross is general (broadcasting, axes) and ~10× slower for one pair of 3-vectors
    return np.array(
        (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])
    )


def frame_along(direction: Vec, up_hint: Vec | None = None) -> NDArray[np.float64]:
    """A rotation whose local x is `direction`, with local z as close to `up_hint` (default +z)
    as it can be: the arm's boxes keep a consistent roll."""
    x = direction / max(math.sqrt(float(direction @ direction)), 1e-12)
    up = np.array((0.0, 0.0, 1.0)) if up_hint is None else up_hint
    y = _cross(up, x)
    if float(y @ y) < 1e-18:  # direction is vertical: any horizontal y will do
        y = _cross(np.array((1.0, 0.0, 0.0)), x)
    y /= math.sqrt(float(y @ y))
    z = _cross(x, y)
    return np.column_stack((x, y, z))


def quaternion_wxyz(r: NDArray[np.float64]) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) of a rotation matrix (Shepperd's method: the largest of the
    four candidates is divided by, so it stays accurate near 180°)."""
    t = r[0, 0] + r[1, 1] + r[2, 2]
    if t > 0:
        s = 2.0 * math.sqrt(1.0 + t)
        q = (0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s)
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = ((r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s)
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = ((r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = ((r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s)
    w, x, y, z = (float(v) for v in q)
    return (w, x, y, z) if w >= 0 else (-w, -x, -y, -z)


def wrist_centre_mm(tool_mm: Vec) -> Vec:
    """Wrist centre for the scanner's objective at `tool_mm` (fixed tool orientation)."""
    return np.asarray(tool_mm, dtype=float) + np.array(
        (-MOUNT_BACK_MM, 0.0, MOUNT_UP_MM + WRIST_TO_FLANGE_MM)
    )


def arm_points_mm(tool_mm: Vec) -> dict[str, Vec]:
    """Joint points of the elbow-up solution: shoulder, elbow, forearm start, wrist, flange."""
    w = wrist_centre_mm(tool_mm)
    j1 = math.atan2(w[1], w[0]) if math.hypot(w[0], w[1]) > 1e-6 else 0.0
    radial = np.array((math.cos(j1), math.sin(j1), 0.0))
    up = np.array((0.0, 0.0, 1.0))
    # the arm plane: coordinates (r along `radial`, h above the shoulder)
    r, h = math.hypot(w[0], w[1]), w[2] - SHOULDER_HEIGHT_MM
    l2 = UPPER_ARM_MM
    l3 = math.hypot(FOREARM_OFFSET_MM, FOREARM_MM)
    dist = math.hypot(r, h)
    ur, uh = (r / dist, h / dist) if dist > 1e-9 else (1.0, 0.0)
    d = min(max(dist, abs(l2 - l3) + 1e-6), l2 + l3 - 1e-6)
    wr, wh = ur * d, uh * d  # the wrist, pulled onto the reachable shell
    a = (l2 * l2 - l3 * l3 + d * d) / (2 * d)
    b = math.sqrt(max(l2 * l2 - a * a, 0.0))
    er, eh = a * ur - b * uh, a * uh + b * ur  # elbow up: left of the shoulder→wrist line
    if eh < a * uh - b * ur:
        er, eh = a * ur + b * uh, a * uh - b * ur
    # the forearm leaves the elbow 70 mm "above" the elbow→wrist line
    phi = math.atan2(FOREARM_OFFSET_MM, FOREARM_MM)
    fr, fh = (wr - er) / l3, (wh - eh) / l3
    c, s = math.cos(-phi), math.sin(-phi)
    ar, ah = c * fr - s * fh, s * fr + c * fh  # forearm axis direction
    kr, kh = wr - FOREARM_MM * ar, wh - FOREARM_MM * ah

    def at(pr: float, ph: float) -> Vec:
        return pr * radial + (SHOULDER_HEIGHT_MM + ph) * up

    wrist = at(wr, wh)
    return {
        "shoulder": at(0.0, 0.0),
        "elbow": at(er, eh),
        "forearm": at(kr, kh),
        "wrist": wrist,
        "flange": wrist - WRIST_TO_FLANGE_MM * up,
        "radial": radial,
    }


def _segment(name: str, a: Vec, b: Vec, width_mm: float, up_hint: Vec | None = None) -> Link:
    d = b - a
    length = math.sqrt(float(d @ d))
    return Link(name, (a + b) / 2, frame_along(d, up_hint), (length, width_mm, width_mm))


def links(tool_mm: Vec) -> list[Link]:
    """Every drawn part of robot and scanner, posed for the objective at `tool_mm`."""
    tool = np.asarray(tool_mm, dtype=float)
    p = arm_points_mm(tool)
    ident = np.eye(3)
    radial = p["radial"]
    side = _cross(np.array((0.0, 0.0, 1.0)), radial)
    scanner_centre = tool + np.array((-SCANNER_LENGTH_MM / 2 - OBJECTIVE_LENGTH_MM, 0.0, 0.0))
    mount_top = tool + np.array((-MOUNT_BACK_MM, 0.0, MOUNT_UP_MM))
    mount_bottom = tool + np.array((-MOUNT_BACK_MM, 0.0, SCANNER_HEIGHT_MM / 2))
    return [
        Link("base", np.array((0.0, 0.0, 100.0)), ident, (180.0, 180.0, 200.0)),
        Link(
            "shoulder",
            p["shoulder"] - np.array((0.0, 0.0, 45.0)),
            frame_along(radial),
            (140.0, 140.0, 110.0),
        ),
        _segment("upper_arm", p["shoulder"], p["elbow"], 80.0, side),
        _segment("elbow", p["elbow"], p["forearm"], 80.0, side),
        _segment("forearm", p["forearm"], p["wrist"], 65.0, side),
        _segment("wrist", p["wrist"], p["flange"], 50.0),
        _segment("mount", mount_top, mount_bottom, 40.0),
        Link(
            "scanner",
            scanner_centre,
            ident,
            (SCANNER_LENGTH_MM, SCANNER_WIDTH_MM, SCANNER_HEIGHT_MM),
        ),
    ]


def objective_centre_mm(tool_mm: Vec) -> Vec:
    """Centre of the objective lens barrel (its front face is the tool point)."""
    return np.asarray(tool_mm, dtype=float) - np.array((OBJECTIVE_LENGTH_MM / 2, 0.0, 0.0))
