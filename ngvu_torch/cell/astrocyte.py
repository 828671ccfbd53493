"""Perisynaptic astrocyte: G-ChI model (De Pitta et al. 2009, J Biol Phys 35:383) with the IP3
receptor gate as a Langevin equation (Shuai & Jung 2002, PNAS 99:3060). Units: ms, nM, mM.

    c_ER = (c0 - C)/c1                                             (closed cell)
    dC/dt = -J_chan - J_pump - J_leak
    J_chan = c1 v1 m_inf^3 n_inf^3 h^3 (C - c_ER),  m_inf = I/(I + d1),  n_inf = C/(C + d5)
    J_pump = v3 C^2/(C^2 + K_ER^2),  J_leak = c1 v2 (C - c_ER)
    dI/dt = J_beta(g) + J_beta(G) + J_delta - J_3K - J_5P
    J_beta(x) = v_beta x^n/(x^n + [K_R (1 + K_p/K_R C/(C + K_pi))]^n)  (Glu and GABA branches)
    J_delta = v_delta/(1 + I/kappa_delta) C^2/(C^2 + K_PLCd^2)
    J_3K = v_3K C^4/(C^4 + K_D^4) I/(I + K_3),  J_5P = r_5P I
    dh = [alpha (1 - h) - beta h] dt + sqrt(var dt) xi,  alpha = a2 d2 (I + d1)/(I + d3), beta = a2 C
    var = (alpha (1 - h) + beta h)/N_IP3   (paper; h kept in [0, 1])
    var = |alpha (1 - h) - beta h|/N_IP3   (authors' code; noise only while 0 <= h <= 1, |h| in J_chan)
"""

from __future__ import annotations

import torch

from ..integrate.gates import hill
from ..state import Var

STATES = (
    Var("ca", "nM", 0.0, 1e5, "astrocytic Ca"),
    Var("ip3", "nM", 0.0, 1e6, "astrocytic IP3"),
    Var("h", "1", -0.5, 1.5, "IP3R gate (Langevin)"),
)


def _plc_beta(x, C, v, k_r, k_p, k_pi, n):
    """J_beta(x) = v x^n/(x^n + K_eff^n), K_eff = K_R (1 + K_p/K_R C/(C + K_pi)) (nM/ms; x in mM)."""
    k_eff = k_r * (1.0 + (k_p / k_r) * C / (C + k_pi))
    return hill(x, k_eff, n, v)


def gate_rates(s, P):
    """IP3R gate opening/closing rates alpha, beta (1/ms)."""
    alpha = P.a2 * P.d2 * (s.ip3 + P.d1) / (s.ip3 + P.d3)
    return alpha, P.a2 * s.ca


def astrocyte_drift(s, P, glu, gaba, abs_h: bool):
    """``(a, b)`` for Ca, IP3 and the deterministic part of h; ``glu``/``gaba`` cleft (mM)."""
    C, ip3 = s.ca, s.ip3
    h = s.h.abs() if abs_h else s.h
    c_er = (P.c0 - C) / P.c1
    minf = ip3 / (ip3 + P.d1)
    ninf = C / (C + P.d5)
    j_chan = P.c1 * P.v1 * (minf * ninf * h) ** 3 * (C - c_er)
    j_pump = P.v3 * C * C / (C * C + P.k_er**2)
    j_leak = P.c1 * P.v2 * (C - c_er)
    production = (
        _plc_beta(glu, C, P.v_beta, P.k_r, P.k_p, P.k_pi, P.n_beta)
        + _plc_beta(gaba, C, P.v_beta_gaba, P.k_r_gaba, P.k_p_gaba, P.k_pi_gaba, P.n_beta)
        + P.v_delta / (1.0 + ip3 / P.kappa_delta) * hill(C, P.k_plcd, 2.0)
    )
    degradation_rate = P.v_3k * hill(C, P.k_d, 4.0) / (ip3 + P.k_3) + P.r_5p
    alpha, beta = gate_rates(s, P)
    return {
        "ca": (-j_chan - j_pump - j_leak, torch.zeros_like(C)),
        "ip3": (production, degradation_rate),
        "h": (alpha, alpha + beta),
    }


def ip3r_noise(s, P, xi, dt, authors_form: bool):
    """Euler-Maruyama increment of h for one step from standard normals ``xi`` (``authors_form``: the
    authors' variance |alpha (1 - h) - beta h|/N_IP3, noise only while 0 <= h <= 1)."""
    alpha, beta = gate_rates(s, P)
    if authors_form:
        var = (alpha * (1.0 - s.h) - beta * s.h).abs() / P.n_ip3r
        inside = (s.h >= 0.0) & (s.h <= 1.0)
        return torch.where(inside, torch.sqrt(var * dt) * xi, 0.0 * xi)
    var = (alpha * (1.0 - s.h) + beta * s.h).clamp(min=0.0) / P.n_ip3r
    return torch.sqrt(var * dt) * xi
