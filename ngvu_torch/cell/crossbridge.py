"""Hai-Murphy latch-bridge model of SMC contraction with cGMP-dependent myosin light-chain
phosphatase (Hai & Murphy 1988; Yang et al. 2005; Dormanns et al. 2015/2016).

Fractions of myosin: free unphosphorylated M = 1 - Mp - AMp - AM, phosphorylated Mp, attached
phosphorylated AMp and attached dephosphorylated (latch) AM::

    dMp/dt  = K4 AMp + K1 M - (K2 + K3) Mp
    dAMp/dt = K3 Mp + K6 AM - (K4 + K5) AMp
    dAM/dt  = K5 AMp - (K7 + K6) AM
    K1 = K6 = gamma_cross Ca^n          (Ca = SMC Ca; astrocytic Ca in the authors' code)
    K2 = K5 = delta_K (k_mlcp_b + k_mlcp_c cGMP^2/(cGMP^2 + K_m_mlcp^2))      (1/s, cGMP in uM)
    F_r = (AMp + AM)/F_r_max                                                   (active fraction)

delta_K = 0.5/k_mlcp_b, so K2 = K5 = 0.5 /s (Dormanns 2015) at cGMP = 0. F_r_max = K3/(K3 + K4) = 0.8
is the saturating-Ca maximum of AMp + AM (the paper's normalisation); 1 leaves F_r unnormalised.
"""

from __future__ import annotations

from ..integrate.gates import hill
from ..state import StateSchema, Var

SCHEMA = StateSchema([
    Var("mp", "1", 0.0, 1.0, "phosphorylated free myosin"),
    Var("amp", "1", 0.0, 1.0, "phosphorylated attached cross-bridges"),
    Var("am", "1", 0.0, 1.0, "dephosphorylated attached (latch) cross-bridges"),
])


def mlcp_rate(cgmp, q):
    """K2 = K5 (1/s) from SMC cGMP (uM)."""
    return q["delta_K"] * (q["k_mlcp_b"] + hill(cgmp, q["K_m_mlcp"], 2, q["k_mlcp_c"]))


def active_fraction(s, q):
    """F_r = (AMp + AM)/F_r_max."""
    return (s["amp"] + s["am"]) / q["F_r_max"]


def rates(s, q, ca_smc, ca_astro, cgmp):
    """Derivatives of :data:`SCHEMA` rows (per second); Ca in uM."""
    ca = ca_smc + q["ca_astro_drive"] * (ca_astro - ca_smc)
    k1 = q["gamma_cross"] * ca ** q["n_cross"]
    k2 = mlcp_rate(cgmp, q)
    mp, amp, am = s["mp"], s["amp"], s["am"]
    m = 1.0 - mp - amp - am
    return {
        "mp": q["K4"] * amp + k1 * m - (k2 + q["K3"]) * mp,
        "amp": q["K3"] * mp + k1 * am - (q["K4"] + k2) * amp,
        "am": k2 * amp - (q["K7"] + k1) * am,
    }
