"""A D415 made of librealsense's own software device, for the driver's tests (hw/realsense.py).

`SoftwareD415` registers a software device with one "Stereo Module" sensor — depth (z16, index 0)
and left IR (y8, index 1) at 848 × 480, with the intrinsics given, a depth scale and the
options a D415 has — in a librealsense context, and injects frames into it
(`software_sensor.on_video_frame`): the driver finds it by its serial number through
`context.query_devices()` and streams it through the sensor API exactly as a camera.

Two things of pyrealsense2 2.59 are worked around here, not in the driver:
- `software_device.add_to(ctx)` leaves the device in the context only while something holds the
  device-info it announces: the context keeps a weak pointer to a device-info that
  `rs2_context_add_software_device` (rs.cpp) makes and drops at once, so `query_devices()` no
  longer lists it when `add_to` returns (measured: 1 device inside the devices-changed callback,
  0 after). The device list of that callback holds the device-info: kept here, the device stays
  listed.
- `rs.option_range(min, max, step, default)` swaps step and default (pyrs_types.cpp builds
  `rs2::option_range{min, max, step, default}` into a struct laid out {min, max, def, step}):
  ranges are built by their fields instead.
"""

from __future__ import annotations

import numpy as np
import pyrealsense2 as rs
from numpy.typing import NDArray

from octbot.camera import Intrinsics

D415_NAME = "Intel RealSense D415"


def option_range(lo: float, hi: float, step: float, default: float) -> rs.option_range:
    r = rs.option_range()
    r.min, r.max, r.step, r.default = lo, hi, step, default
    return r


def rs_intrinsics(
    k: Intrinsics,
    model: rs.distortion = rs.distortion.brown_conrady,
    coeffs: tuple[float, ...] = (0.0,) * 5,
) -> rs.intrinsics:
    """Ours → librealsense's: the D415's rectified depth/IR report Brown-Conrady, all zero."""
    ri = rs.intrinsics()
    ri.width, ri.height = k.width_px, k.height_px
    ri.fx, ri.fy, ri.ppx, ri.ppy = k.fx_px, k.fy_px, k.cx_px, k.cy_px
    ri.model = model
    ri.coeffs = list(coeffs)
    return ri


class SoftwareD415:
    """A software device that looks like a D415 to the driver. `options`: which of the D415's
    options it has (exposure and auto-exposure, emitter, inter-camera sync). `metadata`: frames
    carry `sensor_timestamp` metadata (else only their frame timestamp, hardware clock)."""

    def __init__(
        self,
        ctx: rs.context,
        serial: str,
        intrinsics: Intrinsics,
        fps: int = 30,
        *,
        options: tuple[str, ...] = ("exposure", "emitter", "sync"),
        metadata: bool = True,
        depth_units_m: float = 0.001,
        model: rs.distortion = rs.distortion.brown_conrady,
        coeffs: tuple[float, ...] = (0.0,) * 5,
        stream_fps: tuple[int, ...] | None = None,
    ) -> None:
        self.serial = serial
        self.intrinsics = intrinsics
        self.metadata = metadata
        self.depth_units_m = depth_units_m
        self.device = rs.software_device()
        self.sensor = self.device.add_sensor("Stereo Module")
        ri = rs_intrinsics(intrinsics, model, coeffs)
        self._profiles: dict[tuple[bool, int], rs.video_stream_profile] = {}
        uid = 0
        for rate in stream_fps or (fps,):
            for is_depth in (True, False):
                vs = rs.video_stream()
                vs.type = rs.stream.depth if is_depth else rs.stream.infrared
                vs.index = 0 if is_depth else 1
                vs.uid = uid
                uid += 1
                vs.width, vs.height, vs.fps = intrinsics.width_px, intrinsics.height_px, rate
                vs.bpp = 2 if is_depth else 1
                vs.fmt = rs.format.z16 if is_depth else rs.format.y8
                vs.intrinsics = ri
                p = self.sensor.add_video_stream(vs, rate == fps)
                self._profiles[(is_depth, rate)] = p.as_video_stream_profile()
        self.fps = fps
        self.sensor.add_read_only_option(rs.option.depth_units, depth_units_m)
        # the D415's ranges (librealsense's report of a D415: exposure 1–165000 µs)
        if "exposure" in options:
            self.sensor.add_option(rs.option.exposure, option_range(1, 165_000, 1, 33_000))
            self.sensor.add_option(rs.option.enable_auto_exposure, option_range(0, 1, 1, 1))
        if "emitter" in options:
            self.sensor.add_option(rs.option.emitter_enabled, option_range(0, 2, 1, 1))
        if "sync" in options:
            self.sensor.add_option(rs.option.inter_cam_sync_mode, option_range(0, 260, 1, 0))
        self.device.register_info(rs.camera_info.name, D415_NAME)
        self.device.register_info(rs.camera_info.serial_number, serial)
        self._held: list[rs.device_list] = []
        ctx.set_devices_changed_callback(lambda ev: self._held.append(ev.get_new_devices()))
        self.device.add_to(ctx)
        if not any(d.get_info(rs.camera_info.serial_number) == serial for d in ctx.query_devices()):
            raise AssertionError("the software device is not listed in its context")

    def option(self, option: rs.option) -> float:
        return self.sensor.get_option(option)

    def inject(
        self,
        ir: NDArray[np.uint8],
        depth: NDArray[np.uint16],
        frame_number: int,
        t_hw_s: float,
        *,
        ir_first: bool = False,
    ) -> None:
        """One exposure: its depth frame then its IR frame (or the other way round), both with
        `frame_number` and timestamp `t_hw_s` (camera clock)."""
        t_us = round(t_hw_s * 1e6)
        if self.metadata:
            self.sensor.set_metadata(rs.frame_metadata_value.sensor_timestamp, t_us % 2**32)
        halves = [(True, depth), (False, ir)]
        for is_depth, arr in halves[::-1] if ir_first else halves:
            arr = np.ascontiguousarray(arr)
            f = rs.software_video_frame()
            f.pixels = arr
            f.bpp = arr.itemsize
            f.stride = arr.shape[1] * arr.itemsize
            # the D400's frame timestamps are ms on the camera clock (32-bit µs underneath)
            f.timestamp = (t_us % 2**32) / 1000.0
            f.domain = rs.timestamp_domain.hardware_clock
            f.frame_number = frame_number
            f.profile = self._profiles[(is_depth, self.fps)]
            if is_depth:
                f.depth_units = self.depth_units_m
            self.sensor.on_video_frame(f)


def flat_frame(k: Intrinsics, value: int) -> tuple[NDArray[np.uint8], NDArray[np.uint16]]:
    """An IR and a depth image that tell frames apart (a value and its own gradient)."""
    rows, cols = k.shape
    ir = ((np.arange(rows * cols).reshape(rows, cols) + value) % 251).astype(np.uint8)
    depth = (np.full((rows, cols), 400 + value) + np.arange(cols)[None, :]).astype(np.uint16)
    return ir, depth


def record_db3(
    path: str, serial: str, k: Intrinsics, frames: int, fps: int = 30, t0_s: float = 100.0
) -> None:
    """A `.db3` of `frames` flat frames (numbers 1…, 1/fps apart from `t0_s`) from a software
    D415 wrapped in librealsense's recorder: the recorder hooks the sensor when it starts
    (record_sensor.cpp) and writes the file when it is destroyed."""
    ctx = rs.context()
    fake = SoftwareD415(ctx, serial, k, fps)
    recorder = rs.recorder(path, fake.device)
    profiles = list(fake._profiles.values())
    fake.sensor.open(profiles)
    fake.sensor.start(lambda f: None)
    for n in range(1, frames + 1):
        ir, depth = flat_frame(k, n)
        fake.inject(ir, depth, n, t0_s + n / fps)
    fake.sensor.stop()
    fake.sensor.close()
    del recorder
