"""Kelvin-Voigt visco-elastic vessel wall (Dormanns et al. 2015; arXiv:2504.02540 Sec. 3.3).

Lengths in um, pressures in Pa, time in s::

    dR/dt = R0_pas/eta (R p/h - E(F_r) (R - R0(F_r))/R0(F_r))
    E(F_r) = E_pas + F_r (E_act - E_pas),   R0(F_r) = R0_pas (1 + F_r (alpha - 1))
    h = h_over_R R                                   (Dormanns, paper)
    h = sqrt(R^2 + 2 r_b h_0 + h_0^2) - R            (constant wall area; authors' code)

With h = h_over_R R the steady radius is R* = R0(F_r) (1 + p/(h_over_R E(F_r))), so a unit whose
resting radius must equal its network segment radius R_seg gets
R0_pas = R_seg / ((1 + F_r (alpha - 1)) (1 + p/(h_over_R E))) (:func:`calibrated_r0_pas`);
dilation and constriction then act relative to R_seg. R0_pas is carried per unit as the constant
state ``r0_pas``.
"""

from __future__ import annotations

import torch

from ..errors import ConfigError
from ..state import StateSchema, Var

SCHEMA = StateSchema([
    Var("radius", "um", 1e-3, 1e4, "vessel radius"),
    Var("r0_pas", "um", 1e-3, 1e4, "passive unstressed radius (constant per unit)"),
])


def thickness(radius, q):
    """Wall thickness h (um) at radius R (um)."""
    area = torch.sqrt(radius**2 + 2.0 * q["r_b"] * q["h_0"] + q["h_0"] ** 2) - radius
    return q["h_over_R"] * radius + q["constant_area"] * (area - q["h_over_R"] * radius)


def modulus_and_rest(f_r, r0_pas, q):
    """E(F_r) (Pa) and R0(F_r) (um)."""
    return q["E_pas"] + f_r * (q["E_act"] - q["E_pas"]), r0_pas * (1.0 + f_r * (q["alpha"] - 1.0))


def rates(s, q, f_r, pressure_pa):
    """dR/dt (um/s) and the constant R0_pas."""
    radius, r0_pas = s["radius"], s["r0_pas"]
    e, r0 = modulus_and_rest(f_r, r0_pas, q)
    d_r = r0_pas / q["eta"] * (radius * pressure_pa / thickness(radius, q) - e * (radius - r0) / r0)
    return {"radius": d_r, "r0_pas": torch.zeros_like(r0_pas)}


def calibrated_r0_pas(radius_um, f_r, pressure_pa, q):
    """R0_pas (um) that makes ``radius_um`` the steady radius at active fraction ``f_r`` (h = h_over_R R)."""
    if float(torch.as_tensor(q["constant_area"]).max()) != 0.0:
        raise ConfigError("wall.constant_area = 1 cannot be combined with the per-unit R0_pas calibration "
                          "(paper preset); allowed: wall.constant_area = 0")
    e, rest = modulus_and_rest(f_r, torch.ones_like(f_r), q)
    return radius_um / (rest * (1.0 + pressure_pa / (q["h_over_R"] * e)))
