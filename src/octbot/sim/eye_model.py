"""The simulated anterior eye as OCT sees it: which surfaces a beam meets, at what optical depth,
and how bright each is.

Geometry (SPEC §1 robot frame, mm): beams run along +x (from the scanner toward the patient,
parallel to the optical axis: a telecentric scan), at lateral (y, z). The eye is described by its
corneal apex A and its axis e, a unit vector from the apex into the eye (the mannequin's eyes look
along −x, so e = +x). Surfaces, after the Gullstrand–Le Grand eye (`EyeAnatomy`):

- anterior cornea: sphere of radius 7.8 mm through A; beyond the limbus (5.9 mm from the axis) the
  sclera, opaque and scattering;
- posterior cornea: sphere of radius 6.5 mm, 0.55 mm behind A on the axis;
- iris: a scattering layer on the plane 3.7 mm behind A, with the pupil (radius 2 mm) open;
- lens anterior surface: sphere of radius 10.2 mm, 3.6 mm behind A, seen through the pupil.

Rays go straight (refraction at the cornea moves deeper surfaces by a fraction of a millimetre at
the scan's edge; ignored for speed). Optical depth adds group index × geometric length per medium.

Brightness: a specular surface returns R·exp(−(θ/θ_s)²) into the fibre (θ: tilt between the beam
and the surface normal; θ_s = λ/(2π·w0), half the beam's divergence, because the reflected beam
deviates by 2θ), so the apex reflex is bright and narrow; the surface's diffuse backscatter falls as
cos^p θ. Everything is further weighted by the confocal gate 1/(1 + (Δx/z_R)²) (power; Δx from the
focal plane) — a misaligned eye is off-centre, tilted and dimmer. Speckle comes from a few
scatterers per A-scan whose depths and strengths are a hash of their position on the eye (the
pattern moves with the eye and is the same every time a beam returns to the same spot).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from octbot.oct.config import EyeAnatomy, OctConfig

IRIS_SCATTERERS = 5  # per A-scan; enough for fully developed speckle in the MIP (assumed)
STROMA_SCATTERERS = 2
COMPONENTS = 3 + IRIS_SCATTERERS + STROMA_SCATTERERS


@dataclass(frozen=True)
class Reflectors:
    """Per A-scan (rows) and component (columns): optical depth (mm, from the zero delay) and
    effective reflectance (0 where the beam meets nothing). Column 0 is the first surface."""

    depth_mm: NDArray[np.float64]
    reflectance: NDArray[np.float64]
    hit_x_mm: NDArray[np.float64]  # geometric x of each reflector (robot frame), nan if none


def _hash_uniform(iy: NDArray[np.int64], iz: NDArray[np.int64], salt: int) -> NDArray:
    """A stateless uniform [0, 1) value per integer cell (splitmix64-style mixing)."""
    with np.errstate(over="ignore"):
        h = (iy.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)) ^ (
            iz.astype(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F)
        )
        h ^= np.uint64(salt) * np.uint64(0x165667B19E3779F9)
        h ^= h >> np.uint64(33)
        h *= np.uint64(0xFF51AFD7ED558CCD)
        h ^= h >> np.uint64(33)
        h *= np.uint64(0xC4CEB9FE1A85EC53)
        h ^= h >> np.uint64(33)
    return (h >> np.uint64(11)).astype(np.float64) / float(1 << 53)


def _basis(axis: NDArray) -> tuple[NDArray, NDArray]:
    """Two unit vectors perpendicular to each eye axis (rows), for eye-fixed lateral coordinates."""
    ref = np.zeros_like(axis)
    ref[:, 2] = 1.0
    b1 = np.cross(ref, axis)
    b1 /= np.linalg.norm(b1, axis=1, keepdims=True)
    b2 = np.cross(axis, b1)
    return b1, b2


class EyeModel:
    def __init__(self, cfg: OctConfig, anatomy: EyeAnatomy | None = None) -> None:
        self.cfg = cfg
        self.a = anatomy or cfg.eye
        w0_mm = cfg.sim_lateral_resolution_um * 1e-3 / math.sqrt(2 * math.log(2))
        self.specular_tilt_rad = cfg.center_wavelength_nm * 1e-6 / (2 * math.pi * w0_mm)
        self.rayleigh_mm = cfg.rayleigh_range_mm

    # ------------------------------------------------------------------------------ geometry
    @staticmethod
    def _sphere(y, z, centre, radius):  # type: ignore[no-untyped-def]
        """Near-side intersection x of beams (+x, at y, z) with spheres, and cos of the tilt."""
        rho2 = (y - centre[:, 1]) ** 2 + (z - centre[:, 2]) ** 2
        h2 = radius**2 - rho2
        hit = h2 > 0
        h = np.sqrt(np.where(hit, h2, 0.0))
        return np.where(hit, centre[:, 0] - h, np.nan), h / radius, hit

    def trace(
        self,
        beam_yz_mm: NDArray,
        apex_mm: NDArray,
        axis: NDArray | None,
        zero_delay_x_mm: NDArray | float,
        focal_x_mm: NDArray | float,
    ) -> Reflectors:
        """Reflectors along each beam. `beam_yz_mm` (n, 2) lateral beam positions (robot frame);
        `apex_mm` (n, 3) the corneal apex at each A-scan's time; `axis` (n, 3) unit eye axes
        (None: +x); the zero-delay plane and the focal plane, x (robot frame) per A-scan."""
        a = self.a
        yz = np.asarray(beam_yz_mm, dtype=float)
        n = yz.shape[0]
        y, z = yz[:, 0], yz[:, 1]
        apex = np.broadcast_to(np.asarray(apex_mm, dtype=float), (n, 3))
        e = np.tile([1.0, 0.0, 0.0], (n, 1)) if axis is None else np.broadcast_to(axis, (n, 3))
        x_zd = np.broadcast_to(np.asarray(zero_delay_x_mm, dtype=float), (n,))
        x_f = np.broadcast_to(np.asarray(focal_x_mm, dtype=float), (n,))

        depth = np.zeros((n, COMPONENTS))
        refl = np.zeros((n, COMPONENTS))
        hit_x = np.full((n, COMPONENTS), np.nan)

        # anterior cornea
        c1 = apex + a.cornea_anterior_radius_mm * e
        x1, cos1, hit1 = self._sphere(y, z, c1, a.cornea_anterior_radius_mm)
        p1 = np.stack([x1, y, z], axis=1) - apex
        along1 = np.einsum("ij,ij->i", p1, e)
        rho1 = np.sqrt(np.maximum(np.einsum("ij,ij->i", p1, p1) - along1**2, 0.0))
        cornea = hit1 & (rho1 <= a.limbus_radius_mm)
        sclera_r = a.limbus_radius_mm
        # beyond the limbus: the sclera continues the anterior sphere (or, where the beam misses it,
        # lies at the limbus plane): opaque, scattering
        x_sclera = np.where(hit1, x1, apex[:, 0] + (c1[:, 0] - apex[:, 0])
                            - math.sqrt(max(a.cornea_anterior_radius_mm**2 - sclera_r**2, 0.0)))
        sclera = ~cornea
        d1 = np.where(cornea, x1, x_sclera) - x_zd
        tilt1 = np.arccos(np.clip(np.where(cornea, cos1, 0.5), -1, 1))
        spec = a.cornea_anterior_reflectance * np.exp(-((tilt1 / self.specular_tilt_rad) ** 2))
        diffuse = a.surface_diffuse_reflectance * np.clip(np.cos(tilt1), 0, 1) ** (
            a.surface_diffuse_power
        )
        depth[:, 0] = d1
        refl[:, 0] = np.where(cornea, spec + diffuse, a.sclera_reflectance)
        hit_x[:, 0] = np.where(cornea, x1, x_sclera)

        # posterior cornea
        c2 = apex + (a.cornea_thickness_mm + a.cornea_posterior_radius_mm) * e
        x2, cos2, hit2 = self._sphere(y, z, c2, a.cornea_posterior_radius_mm)
        inner = cornea & hit2 & (x2 > x1)
        x2 = np.where(inner, x2, x1 + a.cornea_thickness_mm)
        d2 = d1 + a.cornea_group_index * (x2 - x1)
        tilt2 = np.arccos(np.clip(np.where(inner, cos2, 1.0), -1, 1))
        r2 = a.cornea_posterior_reflectance * np.exp(-((tilt2 / self.specular_tilt_rad) ** 2))
        r2 += 0.3 * a.surface_diffuse_reflectance * np.cos(tilt2) ** a.surface_diffuse_power
        depth[:, 1] = d2
        refl[:, 1] = np.where(inner, r2, 0.0)
        hit_x[:, 1] = np.where(inner, x2, np.nan)

        # iris plane and pupil
        u_iris = a.iris_depth_mm
        ex = np.where(np.abs(e[:, 0]) > 1e-6, e[:, 0], 1e-6)
        lateral_dot = (y - apex[:, 1]) * e[:, 1] + (z - apex[:, 2]) * e[:, 2]
        x_iris = apex[:, 0] + (u_iris - lateral_dot) / ex
        p_iris = np.stack([x_iris, y, z], axis=1) - apex
        b1, b2 = _basis(e)
        v = np.einsum("ij,ij->i", p_iris, b1)
        w = np.einsum("ij,ij->i", p_iris, b2)
        rho_iris = np.hypot(v, w)
        # near the limbus the posterior cornea curves behind the iris plane: there the iris root
        # meets the cornea (optical path through cornea up to the iris, aqueous after)
        behind = cornea & (x_iris > x1)
        in_pupil = behind & (rho_iris < a.pupil_radius_mm)
        on_iris = behind & ~in_pupil
        x_ci = np.minimum(x2, x_iris)
        d_iris = (d1 + a.cornea_group_index * (x_ci - x1)
                  + a.aqueous_group_index * np.maximum(x_iris - x2, 0.0))

        # lens anterior surface, through the pupil
        c3 = apex + (a.lens_anterior_depth_mm + a.lens_anterior_radius_mm) * e
        x3, cos3, hit3 = self._sphere(y, z, c3, a.lens_anterior_radius_mm)
        lens = in_pupil & hit3 & (x3 > x2)
        d3 = d2 + a.aqueous_group_index * (np.where(lens, x3, x2) - x2)
        tilt3 = np.arccos(np.clip(np.where(lens, cos3, 1.0), -1, 1))
        r3 = a.lens_anterior_reflectance * np.exp(-((tilt3 / self.specular_tilt_rad) ** 2))
        r3 += 0.3 * a.surface_diffuse_reflectance * np.cos(tilt3) ** a.surface_diffuse_power
        depth[:, 2] = d3
        refl[:, 2] = np.where(lens, r3, 0.0)
        hit_x[:, 2] = np.where(lens, x3, np.nan)

        # speckle: scatterers hashed on eye-fixed cells (iris plane coordinates)
        grain = a.speckle_grain_mm
        iv = np.floor(v / grain).astype(np.int64)
        iw = np.floor(w / grain).astype(np.int64)
        thick = a.iris_thickness_mm
        for k in range(IRIS_SCATTERERS):
            col = 3 + k
            uu = _hash_uniform(iv, iw, 2 * k + 1)
            mag = np.sqrt(-np.log(np.maximum(_hash_uniform(iv, iw, 2 * k + 2), 1e-12)))
            u_depth = uu * thick
            strength = np.exp(-2.0 * u_depth / thick) * mag**2  # attenuation into the pigment
            iris_d = d_iris + a.aqueous_group_index * u_depth
            sclera_d = d1 + 0.7 * u_depth  # the top ≈0.25 mm of sclera, group index ≈1.4
            depth[:, col] = np.where(on_iris, iris_d, sclera_d)
            refl[:, col] = np.where(
                on_iris, a.iris_scatter_reflectance * strength,
                np.where(sclera, a.sclera_reflectance * strength, 0.0),
            )
            hit_x[:, col] = np.where(on_iris, x_iris + u_depth, np.nan)
        for k in range(STROMA_SCATTERERS):
            col = 3 + IRIS_SCATTERERS + k
            frac = 0.1 + 0.8 * _hash_uniform(iv, iw, 101 + 2 * k)
            mag2 = -np.log(np.maximum(_hash_uniform(iv, iw, 102 + 2 * k), 1e-12))
            depth[:, col] = d1 + frac * (d2 - d1)
            refl[:, col] = np.where(inner, a.stroma_scatter_reflectance * mag2, 0.0)
            hit_x[:, col] = np.where(inner, x1 + frac * (x2 - x1), np.nan)

        # confocal gate (power), per reflector, from its geometric distance to the focal plane
        gx = np.where(np.isnan(hit_x), x_f[:, None], hit_x)
        gate = 1.0 / (1.0 + ((gx - x_f[:, None]) / self.rayleigh_mm) ** 2)
        return Reflectors(depth, refl * gate, hit_x)
