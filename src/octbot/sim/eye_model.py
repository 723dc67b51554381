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
focal plane) — a misaligned eye is off-centre, tilted and dimmer. The specular surfaces stay exact
discrete reflectors at continuous depth (the apex is tracked to ~10 µm).

Volume scattering (stroma; iris or sclera), fully developed speckle. Each layer is a complex depth
profile on a uniform grid of optical depth (`FIELD_DZ_MM` = 4 µm: ≤ half the 11.6 µm axial FWHM,
so ≈ 3 independent complex-Gaussian scatterers per axial cell) from the layer's front, handed to
`SpectralModel` as a `VolumeLayer`, which synthesizes its spectrum by a non-uniform FFT at the true
k of every sample (sim/spectra.py). The profile at the beam's lateral position (v, w) (eye-fixed
coordinates on the iris plane) is the lateral-PSF-weighted sum of the eye's scatterer columns:
the double-pass amplitude PSF exp(−2r²/w0²) (w0 = 36.5 µm from the 43 µm lateral resolution, the
waist that sets z_R) normalized to unit energy. Storage: the PSF-weighted field is precomputed
once per process on a periodic tile (128 × 128 columns at 10 µm, a quarter of the spot, × 192
depth samples: 25 MB of complex64, seeded by the eye, not the run) by circular convolution;
each lateral repeat of the tile (1.28 mm) starts at another depth (`TILE_SKEW`), so a 12 mm scan
shows no repeated pattern. Between grid columns the profile is interpolated bilinearly and
renormalized to unit variance (the columns' correlation ρ is known), so the statistics are
stationary. So the same spot gives the same speckle, the pattern moves with the eye, and the
amplitude is Rayleigh (speckle contrast std/mean |X| = 0.523 measured, 0.5227 in theory;
tests/test_oct_speckle.py). Brightness is backscatter per mm of path (`*_backscatter_per_mm`),
each sample carrying R'·(its geometric length), so the image does not depend on the grid
(measured: halving both spacings moves the iris's mean by < 0.5 dB). Not modelled: the surface's
tilt across the ≈ 50 µm PSF (the profile starts at the layer's front at the beam), multiple
scattering, the stroma's angle-dependent (lamellar) backscatter.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from octbot.oct.config import EyeAnatomy, OctConfig
from octbot.oct.processing import HAVE_NUMBA
from octbot.sim.spectra import VolumeLayer

COMPONENTS = 3  # the specular surfaces: anterior cornea (or sclera), posterior cornea, lens

# The volume scatterers' eye-fixed field (see the module docstring): lateral grid 10 µm (a quarter
# of the 43 µm spot: ≥ 9 columns per lateral resolution cell), depth grid 4 µm of optical depth
# (≤ half the 11.6 µm axial FWHM, and finer than the 5.4 µm pixel, so the grid has no image in
# the window). The tile repeats every 1.28 mm laterally and 0.77 mm in depth; each lateral repeat
# starts at another depth (TILE_SKEW), so no two tiles of a 12 mm scan show the same pattern.
FIELD_LATERAL_MM = 0.010
FIELD_DZ_MM = 0.004
TILE_LATERAL = 128
TILE_DEPTH = 192
TILE_SKEW = (61, 97)  # depth offset (samples) per lateral tile repeat, v and w
FIELD_SEED = 0x5EC1  # the eye's own: the same eye in every run, whatever `sim.seed`
# layer buffers (optical depth): the stroma to 2.05 mm (the centre is 0.76 mm; the peripheral,
# oblique cornea is cut there), iris / sclera to 0.77 mm (the iris is 0.47 mm; the sclera's
# attenuation leaves −19 dB at 0.77 mm)
STROMA_DEPTH_MM = 2.048
IRIS_DEPTH_MM = 0.768
# the sclera's group index (assumed: collagen tissue as the corneal stroma's 1.389, with which
# the sclera is continuous; the water-richer aqueous is 1.345)
SCLERA_GROUP_INDEX = 1.39


@dataclass(frozen=True)
class Reflectors:
    """Per A-scan (rows) and component (columns): optical depth (mm, from the zero delay) and
    effective reflectance (0 where the beam meets nothing) of the specular surfaces, column 0
    the first; and the volume layers (stroma; iris or sclera) as depth profiles."""

    depth_mm: NDArray[np.float64]
    reflectance: NDArray[np.float64]
    hit_x_mm: NDArray[np.float64]  # geometric x of each reflector (robot frame), nan if none
    volume: tuple[VolumeLayer, ...] = ()


@functools.lru_cache(maxsize=4)
def _field_tile(w0_mm: float, lateral_mm: float, shape: tuple[int, int, int]
                ) -> tuple[NDArray[np.complex64], float]:
    """The eye's scattering field, already weighted by the lateral PSF: complex Gaussian white
    scatterers (unit variance per grid cell and depth sample) convolved, circularly over the
    tile, with the double-pass amplitude PSF exp(−2r²/w0²) normalized to unit energy, so each
    column's profile has unit variance per sample whatever the grid. Returns the tile and the
    correlation of neighbouring columns (1-D, the PSF is separable), for the interpolation's
    normalization."""
    p, q, d = shape
    rng = np.random.default_rng(FIELD_SEED)
    white = rng.standard_normal((p, q, d, 2), dtype=np.float32)
    field = (white[..., 0] + 1j * white[..., 1]) * np.float32(math.sqrt(0.5))

    def psf1(n: int) -> NDArray:
        x = (np.arange(n) - n * (np.arange(n) > n // 2)) * lateral_mm  # circular distances
        h = np.exp(-2 * x**2 / w0_mm**2)
        return h / np.sqrt(np.sum(h**2))

    hv, hw = psf1(p), psf1(q)
    rho = float(np.sum(hv * np.roll(hv, 1)))
    kern = np.fft.fft(hv)[:, None, None] * np.fft.fft(hw)[None, :, None]
    tile = np.fft.ifft2(np.fft.fft2(field, axes=(0, 1)) * kern, axes=(0, 1))
    return tile.astype(np.complex64), rho


def _gather_numpy(tile, rho, fv, fw, count, a0, a1, decay, offset, out):  # type: ignore[no-untyped-def]
    """The profile of each A-scan: the tile's columns bilinearly interpolated at (fv, fw) (grid
    units), normalized to unit variance (the weights' variance with the columns' correlation ρ),
    × the amplitude a0 → a1 (linear in j: the confocal gate over the layer) × decay^j."""
    p, q, d = tile.shape
    for a in np.flatnonzero(count > 0):
        c = int(count[a])
        iv, iw = math.floor(fv[a]), math.floor(fw[a])
        f, g = fv[a] - iv, fw[a] - iw
        var = (((1 - f) ** 2 + f**2 + 2 * f * (1 - f) * rho)
               * ((1 - g) ** 2 + g**2 + 2 * g * (1 - g) * rho))
        j = np.arange(c)
        acc = np.zeros(c, dtype=np.complex64)
        for dv, dw, wt in ((0, 0, (1 - f) * (1 - g)), (1, 0, f * (1 - g)),
                           (0, 1, (1 - f) * g), (1, 1, f * g)):
            cv, cw = iv + dv, iw + dw
            start = offset + TILE_SKEW[0] * (cv // p) + TILE_SKEW[1] * (cw // q)
            acc += wt * tile[cv % p, cw % q, (start + j) % d]
        amp = (a0[a] + (a1[a] - a0[a]) * j / max(c - 1, 1)) * decay[a] ** j
        out[a, :c] = acc * (amp / math.sqrt(var))


if HAVE_NUMBA:
    import numba

    @numba.njit(nogil=True, cache=True)
    def _gather(tile, rho, fv, fw, count, a0, a1, decay, offset, out):  # type: ignore[no-untyped-def]
        # as _gather_numpy, one A-scan at a time
        p, q, d = tile.shape
        for a in range(fv.shape[0]):
            c = count[a]
            if c <= 0:
                continue
            iv = math.floor(fv[a])
            iw = math.floor(fw[a])
            f = fv[a] - iv
            g = fw[a] - iw
            var = (((1 - f) ** 2 + f**2 + 2 * f * (1 - f) * rho)
                   * ((1 - g) ** 2 + g**2 + 2 * g * (1 - g) * rho))
            norm = 1.0 / math.sqrt(var)
            step = (a1[a] - a0[a]) / max(c - 1, 1)
            w00 = np.float32((1 - f) * (1 - g) * norm)
            w10 = np.float32(f * (1 - g) * norm)
            w01 = np.float32((1 - f) * g * norm)
            w11 = np.float32(f * g * norm)
            c00 = tile[iv % p, iw % q]
            c10 = tile[(iv + 1) % p, iw % q]
            c01 = tile[iv % p, (iw + 1) % q]
            c11 = tile[(iv + 1) % p, (iw + 1) % q]
            k00 = (offset + TILE_SKEW[0] * (iv // p) + TILE_SKEW[1] * (iw // q)) % d
            k10 = (offset + TILE_SKEW[0] * ((iv + 1) // p) + TILE_SKEW[1] * (iw // q)) % d
            k01 = (offset + TILE_SKEW[0] * (iv // p) + TILE_SKEW[1] * ((iw + 1) // q)) % d
            k11 = (offset + TILE_SKEW[0] * ((iv + 1) // p) + TILE_SKEW[1] * ((iw + 1) // q)) % d
            row = out[a]
            dec = 1.0
            for j in range(c):
                v = (w00 * c00[k00] + w10 * c10[k10] + w01 * c01[k01] + w11 * c11[k11])
                row[j] = v * np.float32((a0[a] + step * j) * dec)
                dec *= decay[a]
                k00 += 1
                k10 += 1
                k01 += 1
                k11 += 1
                if k00 == d:
                    k00 = 0
                if k10 == d:
                    k10 = 0
                if k01 == d:
                    k01 = 0
                if k11 == d:
                    k11 = 0
else:  # pragma: no cover - numpy fallback
    _gather = _gather_numpy


def _basis(axis: NDArray) -> tuple[NDArray, NDArray]:
    """Two unit vectors perpendicular to each eye axis (rows), for eye-fixed lateral coordinates."""
    ref = np.zeros_like(axis)
    ref[:, 2] = 1.0
    b1 = np.cross(ref, axis)
    b1 /= np.linalg.norm(b1, axis=1, keepdims=True)
    b2 = np.cross(axis, b1)
    return b1, b2


class EyeModel:
    def __init__(self, cfg: OctConfig, anatomy: EyeAnatomy | None = None, *,
                 field_dz_mm: float = FIELD_DZ_MM, field_lateral_mm: float = FIELD_LATERAL_MM
                 ) -> None:
        """`field_dz_mm`, `field_lateral_mm`: the volume field's grid (tests: the image must not
        depend on it)."""
        self.cfg = cfg
        self.a = anatomy or cfg.eye
        w0_mm = cfg.sim_lateral_resolution_um * 1e-3 / math.sqrt(2 * math.log(2))
        self.specular_tilt_rad = cfg.center_wavelength_nm * 1e-6 / (2 * math.pi * w0_mm)
        self.rayleigh_mm = cfg.rayleigh_range_mm
        self.w0_mm = w0_mm
        self.dz_mm = field_dz_mm
        self.lateral_mm = field_lateral_mm
        self.tile, self.tile_rho = _field_tile(
            w0_mm, field_lateral_mm, (TILE_LATERAL, TILE_LATERAL, TILE_DEPTH))

    def _gate(self, x: NDArray, x_f: NDArray) -> NDArray:
        """Confocal gate (power) at geometric x, focal plane at x_f."""
        return 1.0 / (1.0 + ((x - x_f) / self.rayleigh_mm) ** 2)

    def _layer(self, salt: int, fv, fw, count, front_d, front_x, back_x, x_f,  # type: ignore[no-untyped-def]
               r_per_sample, mu_per_sample, length: int) -> VolumeLayer:
        """A volume layer: `count` samples from optical depth `front_d`, each of mean
        reflectance `r_per_sample` (backscatter per mm × the sample's geometric length) under
        the confocal gate (between front_x and back_x) and the round trip's attenuation
        exp(−2μu) (amplitude decay exp(−μ·du) per sample)."""
        n = count.shape[0]
        r = np.broadcast_to(np.asarray(r_per_sample, dtype=float), (n,))
        mu = np.broadcast_to(np.asarray(mu_per_sample, dtype=float), (n,))
        fx = np.where(count > 0, front_x, x_f)
        bx = np.where(count > 0, back_x, x_f)
        a0 = np.sqrt(r * self._gate(fx, x_f))
        a1 = np.sqrt(r * self._gate(bx, x_f))
        out = np.zeros((n, length), dtype=np.complex64)
        ok = count > 0
        _gather(self.tile, self.tile_rho, np.where(ok, fv, 0.0), np.where(ok, fw, 0.0),
                count.astype(np.int64), a0, a1, np.exp(-mu), salt * (TILE_DEPTH // 2), out)
        return VolumeLayer(np.where(ok, front_d, np.nan), out, self.dz_mm, count)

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
        refl[:, 0] = spec * cornea + diffuse  # the sclera: its volume below does the rest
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

        # volume scatterers: the eye-fixed field's profile at the beam's lateral position in the
        # eye (iris-plane coordinates, grid units)
        fv = v / self.lateral_mm
        fw = w / self.lateral_mm
        dz = self.dz_mm
        stroma_samples = round(STROMA_DEPTH_MM / dz)
        iris_samples = round(IRIS_DEPTH_MM / dz)
        # stroma: behind the anterior surface to the posterior one, group index n_c
        du_c = dz / a.cornea_group_index
        n_c = np.where(inner, np.minimum(np.floor((x2 - x1) / du_c) + 1, stroma_samples), 0)
        stroma = self._layer(
            0, fv, fw, n_c.astype(np.int64), d1, x1, x1 + n_c * du_c, x_f,
            a.stroma_backscatter_per_mm * du_c, a.stroma_attenuation_per_mm * du_c,
            stroma_samples)
        # iris (behind the aqueous) or sclera (from its surface), one slot: a beam meets one
        du_i = dz / a.aqueous_group_index
        du_s = dz / SCLERA_GROUP_INDEX
        du = np.where(on_iris, du_i, du_s)
        n_i = np.where(on_iris, np.minimum(np.floor(a.iris_thickness_mm / du_i) + 1,
                                           iris_samples), np.where(sclera, iris_samples, 0))
        front = np.where(on_iris, d_iris, d1)
        front_x = np.where(on_iris, x_iris, np.where(cornea, x1, x_sclera))
        r_per = np.where(on_iris, a.iris_backscatter_per_mm, a.sclera_backscatter_per_mm) * du
        mu = np.where(on_iris, 1.0 / a.iris_thickness_mm, a.sclera_attenuation_per_mm) * du
        back = self._layer(
            1, fv, fw, n_i.astype(np.int64), front, front_x, front_x + n_i * du, x_f, r_per, mu,
            iris_samples)

        # confocal gate (power), per reflector, from its geometric distance to the focal plane
        gx = np.where(np.isnan(hit_x), x_f[:, None], hit_x)
        gate = 1.0 / (1.0 + ((gx - x_f[:, None]) / self.rayleigh_mm) ** 2)
        return Reflectors(depth, refl * gate, hit_x, (stroma, back))
