"""The simulated digitizer: raw B-scans (uint16, as the AlazarTech card delivers) synthesised from
the scene geometry at the B-scan's time.

The scene is read through a callable `geometry(t_s) -> BeamGeometry` (scanner/robot position, galvo
offset, reference-arm stage, corneal apex and eye axis). The digitizer samples it at the first and
the last A-scan of the B-scan and interpolates linearly in between, so motion within a 6.4 ms B-scan
(30 mm/s pursuit: 0.15 mm) shows in the image.

Thread-safety: the world's plants are advanced lazily and are not thread-safe, and this digitizer
runs in the OCT engine's thread. So do not read the `SimWorld` from here: record the geometry on the
event-loop thread (`GeometryRecorder.record(world_geometry(world, t))`, e.g. every control cycle)
and give the digitizer the recorder, which interpolates between recorded samples under a lock.

Axial convention (matches `SimWorld.errors()`): a point at robot-frame x appears at optical depth
apex_target_depth + (x − robot_x − working_distance) − (stage − stage_neutral) in the window, i.e.
the zero-delay plane lies at
x_zd = robot_x + working_distance − apex_target_depth + (stage − neutral): a longer reference arm
(+d) shows the eye d shallower.
"""

from __future__ import annotations

import threading
from bisect import bisect_left
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from octbot.config import Config
from octbot.oct.config import OctConfig
from octbot.oct.scan import RawBscan, ScanPattern
from octbot.sim.devices import SimDevice
from octbot.sim.eye_model import EyeModel
from octbot.sim.spectra import SpectralModel


@dataclass(frozen=True)
class BeamGeometry:
    """The scene at one instant (robot frame, mm)."""

    t_s: float
    scanner_mm: tuple[float, float, float]  # the robot's tool point; focal point = +WD along x
    galvo_offset_mm: tuple[float, float]  # actual aiming offset (y, z) at the focal plane
    ref_arm_mm: float  # reference-arm stage position
    apex_mm: tuple[float, float, float]  # corneal apex of the imaged eye
    eye_axis: tuple[float, float, float] = (1.0, 0.0, 0.0)  # apex → into the eye (unit)
    eye_present: bool = True


@dataclass(frozen=True)
class RigOptics:
    """The numbers that tie the OCT window to the robot frame (main config: `sim.scanner.*`,
    `control.stage_neutral_mm`)."""

    working_distance_mm: float = 93.0  # paper §III-A
    stage_neutral_mm: float = 75.0
    apex_target_depth_mm: float = 1.0

    @classmethod
    def from_config(cls, cfg) -> RigOptics:  # type: ignore[no-untyped-def]
        """From an `octbot.config.Config`."""
        sc = cfg.sim.scanner
        return cls(sc.working_distance_mm, cfg.control.stage_neutral_mm, sc.apex_target_depth_mm)


GeometryFn = Callable[[float], BeamGeometry]


def world_geometry(world, t_s: float) -> BeamGeometry:  # type: ignore[no-untyped-def]
    """Sample a `SimWorld` at `t_s` (on the event loop's thread, under the world's lock)."""
    with world.lock:
        world.advance(t_s)
        apex = world.head.apex_mm(world.target_eye, t_s)
        robot = world.robot.position_mm
        galvo = world.galvo.offset_mm
        stage = world.stage.position_mm
        present = world.head.present
    return BeamGeometry(
        t_s=t_s,
        scanner_mm=tuple(float(v) for v in robot),
        galvo_offset_mm=tuple(float(v) for v in galvo),
        ref_arm_mm=float(stage),
        apex_mm=tuple(float(v) for v in apex),
        eye_present=bool(present),
    )


class GeometryRecorder:
    """Thread-safe history of recorded geometry; calling it interpolates linearly at `t_s`
    (held at the ends). Record from the event loop's thread, read from the digitizer's thread."""

    def __init__(self, history: int = 4096) -> None:
        self._samples: deque[BeamGeometry] = deque(maxlen=history)
        self._lock = threading.Lock()

    @property
    def empty(self) -> bool:
        with self._lock:
            return not self._samples

    def record(self, sample: BeamGeometry) -> None:
        with self._lock:
            if self._samples and sample.t_s < self._samples[-1].t_s:
                raise ValueError("geometry samples must be recorded in time order")
            self._samples.append(sample)

    def __call__(self, t_s: float) -> BeamGeometry:
        with self._lock:
            if not self._samples:
                raise LookupError("no geometry recorded yet")
            samples = list(self._samples)
        times = [s.t_s for s in samples]
        i = bisect_left(times, t_s)
        if i <= 0:
            return samples[0]
        if i >= len(samples):
            return samples[-1]
        a, b = samples[i - 1], samples[i]
        f = (t_s - a.t_s) / (b.t_s - a.t_s) if b.t_s > a.t_s else 1.0
        return _lerp(a, b, f, t_s)


def _lerp(a: BeamGeometry, b: BeamGeometry, f: float, t_s: float) -> BeamGeometry:
    def mix(u, v):  # type: ignore[no-untyped-def]
        return tuple(float(x + f * (y - x)) for x, y in zip(u, v, strict=True))

    return BeamGeometry(
        t_s, mix(a.scanner_mm, b.scanner_mm), mix(a.galvo_offset_mm, b.galvo_offset_mm),
        float(a.ref_arm_mm + f * (b.ref_arm_mm - a.ref_arm_mm)), mix(a.apex_mm, b.apex_mm),
        mix(a.eye_axis, b.eye_axis), a.eye_present and b.eye_present,
    )


def aligned_geometry(
    apex_mm: tuple[float, float, float] = (440.0, -31.5, 400.0),
    *,
    scanner_offset_mm: tuple[float, float, float] = (0.0, 0.0, 0.0),
    galvo_mm: tuple[float, float] = (0.0, 0.0),
    ref_arm_mm: float | None = None,
    optics: RigOptics | None = None,
    t_s: float = 0.0,
) -> BeamGeometry:
    """A scene with the scanner aligned on the apex (focal point on it, axis through it, stage at
    neutral: the apex at its target depth, the pupil centred), then moved by `scanner_offset_mm`
    (robot frame), with a galvo offset and a stage position. Default apex: the built-in
    mannequin's left eye."""
    o = optics or RigOptics()
    scanner = (apex_mm[0] - o.working_distance_mm + scanner_offset_mm[0],
               apex_mm[1] + scanner_offset_mm[1], apex_mm[2] + scanner_offset_mm[2])
    stage = o.stage_neutral_mm if ref_arm_mm is None else ref_arm_mm
    return BeamGeometry(t_s, scanner, galvo_mm, stage, apex_mm)


def static_geometry(sample: BeamGeometry) -> GeometryFn:
    """A scene that never changes (tests, calibration)."""
    return lambda t_s: sample


class SimDigitizer:
    """Synthesises raw B-scans along a scan pattern from the geometry callable."""

    def __init__(
        self,
        cfg: OctConfig,
        geometry: GeometryFn,
        optics: RigOptics | None = None,
        *,
        seed: int = 0,
    ) -> None:
        self.cfg = cfg
        self.geometry = geometry
        self.optics = optics or RigOptics()
        self.spectra = SpectralModel(cfg, seed)
        self.eye = EyeModel(cfg)
        self.count = 0

    def _ascan_scene(self, pattern: ScanPattern, index: int, t_s: float):  # type: ignore[no-untyped-def]
        g0 = self.geometry(t_s)
        g1 = self.geometry(t_s + pattern.active_s)
        f = pattern.ascan_times_s() / pattern.active_s if pattern.active_s > 0 else 0.0
        f = np.asarray(f)[:, None]

        def lerp(u, v):  # type: ignore[no-untyped-def]
            u = np.asarray(u, dtype=float)
            return u + f * (np.asarray(v, dtype=float) - u)

        scanner = lerp(g0.scanner_mm, g1.scanner_mm)
        galvo = lerp(g0.galvo_offset_mm, g1.galvo_offset_mm)
        stage = lerp([g0.ref_arm_mm], [g1.ref_arm_mm])[:, 0]
        apex = lerp(g0.apex_mm, g1.apex_mm)
        axis = lerp(g0.eye_axis, g1.eye_axis)
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        o = self.optics
        beam_yz = scanner[:, 1:] + galvo + pattern.positions_mm[index]
        focal_x = scanner[:, 0] + o.working_distance_mm
        zero_delay_x = focal_x - o.apex_target_depth_mm + (stage - o.stage_neutral_mm)
        return g0, beam_yz, apex, axis, zero_delay_x, focal_x, g0.eye_present and g1.eye_present

    def read(self, pattern: ScanPattern, index: int, t_s: float, *,
             volume_id: int | None = None) -> RawBscan:
        """B-scan `index` of `pattern` whose first A-scan is at `t_s`."""
        g0, beam_yz, apex, axis, x_zd, x_f, present = self._ascan_scene(pattern, index, t_s)
        n = pattern.ascans
        if present:
            refl = self.eye.trace(beam_yz, apex, axis, x_zd, x_f)
            amp = self.spectra.amplitude_counts(refl.reflectance, refl.depth_mm)
            volume = tuple(self.spectra.volume_counts(layer) for layer in refl.volume)
            data = self.spectra.synthesize(refl.depth_mm, amp, volume=volume)
        else:
            data = self.spectra.synthesize(np.zeros((n, 1)), np.zeros((n, 1)))
        self.count += 1
        return RawBscan(
            data=data, t_s=t_s, pattern=pattern.name, index=index,
            offset_mm=(float(g0.galvo_offset_mm[0]), float(g0.galvo_offset_mm[1])),
            volume_id=volume_id, volume_bscans=pattern.bscans if volume_id is not None else 0,
        )

    def mirror(self, depth_mm: float, ascans: int = 64) -> NDArray[np.uint16]:
        """A calibration mirror at this optical depth (no eye)."""
        return self.spectra.mirror(depth_mm, ascans)


class GeometryFeed(SimDevice):
    """Samples the simulated world's beam geometry on the loop's thread (the plants are not
    thread-safe) at the EGM rate and hands it to `sink`: a `GeometryRecorder` for the digitizer's
    thread, or the pipe to the OCT process."""

    name = "oct_geometry"

    def __init__(self, world, clock, sink: Callable[[BeamGeometry], None]) -> None:  # type: ignore[no-untyped-def]
        super().__init__(world, clock)
        self.sink = sink

    async def run(self, state) -> None:  # type: ignore[no-untyped-def]
        state.device(self.name).link = "up"
        async for t in self._periodic(self.world.cfg.sim.robot.rate_hz):
            self.sink(world_geometry(self.world, t))


def process_digitizer(cfg: Config) -> tuple[SimDigitizer, Callable[[object], None]]:
    """The simulated digitizer for the OCT engine's own process (`oct.process.OctProcess`): a
    module-level function, so the spawned child finds it by name. Returns the digitizer and what
    takes each beam-geometry sample the parent sends."""
    recorder = GeometryRecorder()
    digitizer = SimDigitizer(cfg.oct, recorder, RigOptics.from_config(cfg), seed=cfg.sim.seed)
    return digitizer, recorder.record  # type: ignore[return-value]
