"""The gamma probe's response: expected count rate from point sources of Tc-99m.

Shared by the simulator (sim_harness/radiotracer.py, which draws the counts) and the localiser
(client/localise.py, which fits the same model to the counts to find the nodes). Pure numpy.

It lives in client/ because both need it and only one direction of import is allowed:
sim_harness may import client, client may not import sim_harness (tests/test_layout.py). It is
not part of the wire, so it stays out of contract/.

rate [counts/s] = S * A * g(theta) * (r0 / r)^2 * exp(-mu * d) + background, with S the
sensitivity at r0 on the axis in air, A the activity [MBq], theta the angle between the probe
axis and the direction to the source, g the collimator's angular response (a Gaussian of the
given FWHM, never below the side shield's transmission), r the distance from the probe face
(never below min_distance_m) and d the path length through tissue [m].
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

LN2 = math.log(2.0)
TC99M_HALF_LIFE_S = 6.01 * 3600.0  # Tc-99m, 140.5 keV
MU_SOFT_TISSUE_PER_M = 15.0  # 0.15 /cm at 140 keV: half-value layer ln 2 / mu = 4.6 cm


@dataclasses.dataclass(frozen=True)
class ProbeModel:
    """The probe's response.

    Defaults: a probe vendor's published performance criteria; the SENSEI probe's own figures
    are not published.

    sensitivity_cps_per_mbq: on the axis, in air, at reference_distance_m from the face (the
    criterion "> 5,000 cps/MBq" names no distance; taking it at 1 cm is the conservative
    reading: about 500 cps/MBq at the 3 cm standoff). fwhm_deg: full width at half maximum of
    the angular response (criterion < 40 deg). shield_transmission: what the side shielding
    lets through outside the collimator's opening (criterion > 99.9 % shielding: 1e-3).
    mu_per_m: linear attenuation in soft tissue at 140 keV [1/m]. min_distance_m: the inverse
    square is capped here (the crystal is not a point).
    """

    sensitivity_cps_per_mbq: float = 5000.0
    reference_distance_m: float = 0.01
    fwhm_deg: float = 40.0
    shield_transmission: float = 1e-3
    mu_per_m: float = MU_SOFT_TISSUE_PER_M
    min_distance_m: float = 0.005

    def __post_init__(self) -> None:
        for name in ("sensitivity_cps_per_mbq", "reference_distance_m", "fwhm_deg",
                     "min_distance_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)}")
        if not 0 <= self.shield_transmission < 1:
            raise ValueError(f"shield_transmission: must be in [0, 1), got "
                             f"{self.shield_transmission}")
        if not self.mu_per_m >= 0:
            raise ValueError(f"mu_per_m: must be >= 0, got {self.mu_per_m}")

    def to_dict(self) -> dict[str, float]:
        """Return the model as a plain dict of its fields."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ProbeModel:
        """Build a model from `to_dict`'s output; unknown keys are ignored, missing ones default."""
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: float(v) for k, v in d.items() if k in names})

    def angular_response(self, cos_theta: np.ndarray) -> np.ndarray:
        """Return g(theta) in [shield_transmission, 1] from cos(theta) [...].

        g = exp(-4 ln2 theta^2 / FWHM^2), 1/2 at theta = FWHM / 2, never below the shield's
        transmission (behind the face, theta > 90 deg, only the shield's transmission).
        """
        theta = np.arccos(np.clip(cos_theta, -1.0, 1.0))
        fwhm = math.radians(self.fwhm_deg)
        g = np.exp(-4.0 * LN2 * (theta / fwhm) ** 2)
        g = np.where(theta <= math.pi / 2, g, 0.0)
        return np.maximum(g, self.shield_transmission)

    def unit_rate_cps(self, face_world: np.ndarray, axis_world: np.ndarray,
                      source_world: np.ndarray, tissue_m: np.ndarray | float = 0.0) -> np.ndarray:
        """Count rate per MBq [cps/MBq] of each source seen from each face pose.

        face_world [T, 3] and unit axis_world [T, 3] (the probe axis, out of the face);
        source_world [S, 3]; tissue_m [T, S] path lengths through tissue [m]. Returns [T, S].
        """
        face = np.asarray(face_world, np.float64).reshape(-1, 3)
        axis = np.asarray(axis_world, np.float64).reshape(-1, 3)
        src = np.asarray(source_world, np.float64).reshape(-1, 3)
        d = src[None, :, :] - face[:, None, :]
        r = np.linalg.norm(d, axis=-1)
        cos = np.einsum("tsk,tk->ts", d, axis) / np.maximum(r, 1e-12)
        r_eff = np.maximum(r, self.min_distance_m)
        geometric = (self.reference_distance_m / r_eff) ** 2
        atten = np.exp(-self.mu_per_m * np.asarray(tissue_m, np.float64))
        return self.sensitivity_cps_per_mbq * self.angular_response(cos) * geometric * atten

    def effective_solid_angle_sr(self) -> float:
        """Return the integral of g over the hemisphere in front of the face [sr]."""
        theta = np.linspace(0.0, math.pi / 2, 4001)
        g = self.angular_response(np.cos(theta))
        f = g * np.sin(theta)
        return float(2 * math.pi * np.sum((f[1:] + f[:-1]) / 2 * np.diff(theta)))

    def background_cps(self, concentration_mbq_per_m3: float) -> float:
        """Return the rate from a uniform activity concentration in front of the face [cps].

        The concentration fills the half-space in front of the face: S c r0^2 Omega_eff / mu,
        independent of the standoff (each shell's volume grows as r^2 and the inverse square cancels
        it; the tissue attenuates along the depth). A flat tissue below a perpendicular probe; with
        mu = 0 it diverges (inf).
        """
        if self.mu_per_m == 0:
            return math.inf
        return (self.sensitivity_cps_per_mbq * concentration_mbq_per_m3
                * self.reference_distance_m**2 * self.effective_solid_angle_sr() / self.mu_per_m)


def decay_factor(elapsed_s: float, half_life_s: float = TC99M_HALF_LIFE_S) -> float:
    """Share of the activity left after elapsed_s [s]."""
    return float(2.0 ** (-elapsed_s / half_life_s))


def half_value_layer_m(mu_per_m: float) -> float:
    """Tissue thickness that halves the rate [m]: ln 2 / mu."""
    return LN2 / mu_per_m


def probe_axis(pose: np.ndarray) -> np.ndarray:
    """Return the probe axis (the tip frame's z, out of the face) [..., 3] of poses [..., 7].

    Poses carry scalar-first unit quaternions; the axis is the rotation matrix's third column.
    """
    q = np.asarray(pose, np.float64)[..., 3:7]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], -1)
