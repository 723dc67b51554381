"""The console's 3D scene: robot and scanner posed from the robot's feedback, the beam, the
mannequin (ground truth on the simulated rig), the eye and pupil estimates, the eye cameras'
frustums, the workspace box and the recovery pose.

The robot frame is in mm; viser's scene is drawn in metres (its camera and grid are tuned for
them), so every position is scaled by `M` on the way in. Updates run in the console's worker
thread; a node is only re-sent when it moved, so a still rig costs no messages."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import viser

from octbot.config import Config, EyeCameraPose
from octbot.state import Vec
from octbot.ui import robot_model
from octbot.ui.snapshot import Snapshot, scanner_focal_mm

M = 1e-3  # mm → m

STATE_COLOURS: dict[str, tuple[int, int, int]] = {
    "Recovery": (150, 150, 150),
    "TrackEye": (245, 150, 20),
    "TrackPupil": (30, 170, 60),
}
ROBOT_ORANGE = (236, 110, 30)  # ABB robots are orange
SCANNER_GREY = (70, 75, 85)
SKIN = (225, 190, 165)
MOVED_MM = 0.05  # a node that moved less is not re-sent (invisible at the scene's scale)


def _wxyz(rotation: np.ndarray) -> tuple[float, float, float, float]:
    return robot_model.quaternion_wxyz(rotation)


# a unit cube (centred, edge 1): the robot's links are instances of it, scaled per link, so the
# whole arm is one batched mesh and one pose message per tick instead of two per link
_CUBE_VERTICES = np.array(
    [(x, y, z) for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)], dtype=np.float32
)
_CUBE_FACES = np.array(
    [
        (0, 1, 3),
        (0, 3, 2),
        (4, 6, 7),
        (4, 7, 5),  # −x, +x
        (0, 4, 5),
        (0, 5, 1),
        (2, 3, 7),
        (2, 7, 6),  # −y, +y
        (0, 2, 6),
        (0, 6, 4),
        (1, 5, 7),
        (1, 7, 3),  # −z, +z
    ],
    dtype=np.uint32,
)


def camera_rotation(pose: EyeCameraPose) -> np.ndarray:
    """Camera-to-robot rotation in viser's (OpenCV) camera convention: +z forward, +x right,
    +y down, for a camera at `pose` looking at its `look_at_mm` with the world's +z up."""
    z = np.asarray(pose.look_at_mm, float) - np.asarray(pose.position_mm, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, np.array((0.0, 0.0, 1.0)))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.column_stack((x, y, z))


class _Node:
    """A scene handle plus what was last sent, so unchanged poses are not re-sent."""

    def __init__(self, handle: Any) -> None:
        self.h = handle
        self.pos: np.ndarray | None = None
        self.shown = True

    def show(self, visible: bool) -> None:
        if visible != self.shown:
            self.h.visible = visible
            self.shown = visible

    def place(self, position_mm: Vec) -> None:
        self.show(True)
        p = np.asarray(position_mm, float)
        if self.pos is None or np.max(np.abs(p - self.pos)) > MOVED_MM:
            self.h.position = tuple(p * M)
            self.pos = p


class Scene:
    def __init__(self, server: viser.ViserServer, cfg: Config) -> None:
        self.cfg = cfg
        sc = server.scene
        self.working_distance_mm = cfg.control.working_distance_mm
        sc.set_up_direction("+z")
        sc.add_grid(
            "/floor",
            width=1.2,
            height=1.2,
            cell_size=0.05,
            section_size=0.25,
            position=(0.3, 0.0, 0.0),
        )
        sc.add_frame("/robot_frame", axes_length=0.08, axes_radius=0.003)
        sc.add_label(
            "/robot_frame/label", "robot base (+x toward patient)", position=(0.0, 0.0, -0.02)
        )
        # the workspace the supervisor keeps the scanner in, and where it withdraws to
        lo = np.asarray(cfg.safety.workspace_min_mm, float)
        hi = np.asarray(cfg.safety.workspace_max_mm, float)
        sc.add_box(
            "/workspace",
            color=(40, 110, 220),
            dimensions=tuple((hi - lo) * M),
            wireframe=True,
            position=tuple((lo + hi) / 2 * M),
        )
        sc.add_label("/workspace/label", "workspace", position=tuple((hi - lo) / 2 * M))
        rec = np.asarray(cfg.control.recovery_mm, float)
        sc.add_icosphere("/recovery", radius=0.006, color=(40, 110, 220), position=tuple(rec * M))
        sc.add_label("/recovery/label", "recovery pose", position=(0.0, 0.0, 0.01))
        # eye cameras (fixed base): their poses live in the simulated rig's config
        ec = cfg.sim.eye_camera
        aspect = math.tan(math.radians(ec.hfov_deg) / 2) / math.tan(math.radians(ec.vfov_deg) / 2)
        for side, pose in (("left", ec.left), ("right", ec.right)):
            sc.add_camera_frustum(
                f"/eye_camera_{side}",
                fov=math.radians(ec.vfov_deg),
                aspect=aspect,
                scale=0.06,
                color=(120, 60, 200),
                wxyz=_wxyz(camera_rotation(pose)),
                position=tuple(np.asarray(pose.position_mm) * M),
                thickness=0.002,
            )
            sc.add_label(f"/eye_camera_{side}/label", f"eye camera {side}")
        # the robot and the scanner: one box per link, one batched mesh for them all
        links = robot_model.links(rec)
        colours = [
            (60, 60, 60)
            if k.name == "base"
            else SCANNER_GREY
            if k.name in ("scanner", "mount")
            else ROBOT_ORANGE
            for k in links
        ]
        self._link_key: np.ndarray | None = None
        self.arm = sc.add_batched_meshes_simple(
            "/robot/links",
            _CUBE_VERTICES,
            _CUBE_FACES,
            batched_wxyzs=np.array([_wxyz(k.rotation) for k in links]),
            batched_positions=np.array([k.centre_mm for k in links]) * M,
            batched_scales=np.array([k.size_mm for k in links]) * M,
            batched_colors=np.array(colours, dtype=np.uint8),
            flat_shading=True,
            lod="off",
        )
        # a cylinder's axis is its local z: turned onto +x (the optical axis), once
        self.objective = _Node(
            sc.add_cylinder(
                "/robot/objective",
                radius=robot_model.OBJECTIVE_RADIUS_MM * M,
                height=robot_model.OBJECTIVE_LENGTH_MM * M,
                color=(30, 30, 35),
                wxyz=_wxyz(
                    robot_model.frame_along(np.array((0.0, 0.0, -1.0)), np.array((1.0, 0.0, 0.0)))
                ),
            )
        )
        self.beam = sc.add_line_segments(
            "/beam", points=np.zeros((2, 2, 3)), colors=STATE_COLOURS["Recovery"], thickness=0.0015
        )
        self._beam_colour = STATE_COLOURS["Recovery"]
        self._beam_key: tuple[float, ...] | None = None
        self.focal = _Node(sc.add_icosphere("/focal_point", radius=0.0025, color=(255, 40, 40)))
        # the mannequin (ground truth; on a real rig it is not drawn): one frame at the midpoint
        # of the corneal apices, the head and eyes fixed in it, so a moving head is one message
        half_ipd = cfg.sim.head.ipd_mm / 2
        self.mannequin = _Node(sc.add_frame("/mannequin", show_axes=False))
        sc.add_icosphere(
            "/mannequin/head",
            radius=1.0,
            color=SKIN,
            scale=(0.1, 0.075, 0.11),
            position=(0.1, 0.0, 0.015),
            subdivisions=3,
        )
        disc = _wxyz(robot_model.frame_along(np.array((0.0, 0.0, 1.0)), np.array((-1.0, 0.0, 0.0))))
        for e, side in (("left", -1.0), ("right", 1.0)):  # the patient's left is −y
            sc.add_icosphere(
                f"/mannequin/eye_{e}",
                radius=0.012,
                color=(250, 250, 250),
                position=(0.012, side * half_ipd * M, 0.0),
            )
            sc.add_cylinder(
                f"/mannequin/pupil_{e}",
                radius=0.0045,
                height=0.001,
                color=(30, 30, 50),
                wxyz=disc,
                position=(-0.0003, side * half_ipd * M, 0.0),
            )
        self.mannequin.show(False)
        # the estimates: eye apices from each eye camera, the pupil from the pupil cameras
        self._estimate_key: bytes | None = None
        self.estimates = sc.add_point_cloud(
            "/estimates",
            points=np.zeros((1, 3), np.float32),
            colors=(255, 140, 0),
            point_size=0.006,
            point_shape="circle",
            precision="float32",
            visible=False,
        )
        self._estimates_shown = False

    # ------------------------------------------------------------------------------ updates
    def update(self, snap: Snapshot) -> None:
        if snap.robot is not None:
            self._pose_robot(snap)
        self._pose_head(snap)
        self._pose_estimates(snap)

    def _pose_robot(self, snap: Snapshot) -> None:
        assert snap.robot is not None
        tool = np.asarray(snap.robot.position_mm, float)
        if self._link_key is None or np.max(np.abs(tool - self._link_key)) > MOVED_MM:
            self._link_key = tool
            links = robot_model.links(tool)
            self.arm.batched_positions = np.array([k.centre_mm for k in links]) * M
            self.arm.batched_wxyzs = np.array([_wxyz(k.rotation) for k in links])
            self.objective.place(robot_model.objective_centre_mm(tool))
        focal = scanner_focal_mm(tool, self.working_distance_mm)
        offset = (0.0, 0.0)
        if snap.galvo is not None:
            offset = snap.galvo.offset_mm
        elif snap.control is not None:
            offset = snap.control.galvo_offset_mm
        aim = focal + np.array((0.0, offset[0], offset[1]))
        self.focal.place(aim)
        key = tuple(np.round(np.concatenate((tool, aim)) / MOVED_MM))
        colour = STATE_COLOURS.get(snap.control.state if snap.control else "", (150, 150, 150))
        if key != self._beam_key:
            # objective → aimed focal point, and on through the depth window
            beyond = aim + np.array((self.cfg.sim.scanner.depth_window_mm, 0.0, 0.0))
            self.beam.points = np.array(((tool, aim), (aim, beyond))) * M
            self._beam_key = key
        if colour != self._beam_colour:
            self.beam.colors = np.array(colour, dtype=np.uint8)
            self._beam_colour = colour

    def _pose_head(self, snap: Snapshot) -> None:
        truth = snap.truth
        if truth is None or not truth.present:
            self.mannequin.show(False)
            return
        self.mannequin.place((truth.apex_left_mm + truth.apex_right_mm) / 2)

    def _pose_estimates(self, snap: Snapshot) -> None:
        points: list[Vec] = []
        colours: list[tuple[int, int, int]] = []
        for est, colour in ((snap.eye_left, (255, 140, 0)), (snap.eye_right, (220, 0, 160))):
            if est is None or snap.t_s - est.t_s > 1.0:  # a stale estimate is not shown
                continue
            for p in (est.left_mm, est.right_mm):
                if p is not None:
                    points.append(np.asarray(p, float))
                    colours.append(colour)
        pupil, robot = snap.pupil, snap.robot
        if pupil is not None and pupil.found and robot is not None and snap.t_s - pupil.t_s < 0.5:
            focal = scanner_focal_mm(robot.position_mm, self.working_distance_mm)
            points.append(focal + np.asarray(pupil.position_mm, float))
            colours.append((0, 200, 230))
        if not points:
            if self._estimates_shown:
                self.estimates.visible = False
                self._estimates_shown = False
            return
        pts = np.array(points) * M
        key = np.round(pts / (MOVED_MM * M)).astype(np.int64).tobytes() + bytes(len(pts))
        if key != self._estimate_key:
            self.estimates.points = pts.astype(np.float32)
            self.estimates.colors = np.array(colours, dtype=np.uint8)
            self._estimate_key = key
        if not self._estimates_shown:
            self.estimates.visible = True
            self._estimates_shown = True
