"""Pre-synaptic bouton: Hodgkin-Huxley membrane and bouton calcium (Glu and GABA neurons alike).

Units: ms, mV, nM (Ca, IP3), mM (transmitters), uA/cm^2, mS/cm^2 (Tewari & Majumdar 2012 lineage,
as in the authors' code). Each state is returned as a pair ``(a, b)`` with ``dx/dt = a - b x``
(see :mod:`ngvu_torch.integrate.gates`).

Membrane (HH 1952 shifted by -5 mV so that rest is -70 mV; Hermann et al. Sec. 3.2):
    C dV/dt = I_app - g_Na m^3 h (V - E_Na) - g_K n^4 (V - E_K) - g_L (V - E_L)
    alpha_n = 0.01 (-V-60)/(exp((-V-60)/10) - 1),  beta_n = 0.125 exp((-V-70)/80)
    alpha_m = 0.1 (-V-45)/(exp((-V-45)/10) - 1),   beta_m = 4 exp((-V-70)/18)
    alpha_h = 0.07 exp((-V-70)/20),                beta_h = 1/(exp((-V-40)/10) + 1)
Fast Ca (N-type channel, PMCA, plasma-membrane leak; Tewari & Majumdar 2012):
    dm_c/dt = (1/(1 + exp((V_half - V)/k_Ca)) - m_c)/tau_mc
    dc/dt = -(I_Ca + I_PMCA + I_leak) S/(2 F Vol) - J_IP3R - J_ERleak - J_SERCA
    I_Ca = p_Ca rho_Ca m_c^2 (V - V_Ca),  I_PMCA = I_p c^2/(c^2 + K_pump^2),  I_leak = g_leak (V - V_Ca)
Slow Ca (modified Li-Rinzel; Shuai & Jung 2002):
    dc_ER/dt = (J_IP3R + J_ERleak + J_SERCA)/c1
    J_IP3R = c1 v1 m_inf^3 n_inf^3 q^3 (c - c_ER), m_inf = p/(p + d1), n_inf = c/(c + d5)
    J_ERleak = c1 v2 (c - c_ER),  J_SERCA = v3 c^2/(c^2 + k3^2)
    dq/dt = a2 d2 (p + d1)/(p + d3) (1 - q) - a2 c q
IP3 (Nadkarni & Jung 2008), driven by glutamate g (extra-synaptic in the paper, own cleft in the
authors' code) and, in the authors' code, cleft GABA:
    dp/dt = k_IP3 (p_rest - p) + v_glu g^n/(g^n + k_glu^n) + v_gaba G^n'/(G^n' + k_gaba^n')
"""

from __future__ import annotations

import math

import torch

from ..integrate.gates import hill, vtrap
from ..state import Var

V_REST = -70.0  # mV, rest of the shifted HH membrane (HH 1952 shifted by -5 mV; Hermann et al. Sec. 3.2)

STATES = (
    Var("v", "mV", -150.0, 100.0, "membrane potential"),
    Var("m", "1", -1e-6, 1.0 + 1e-6, "Na activation"),
    Var("h", "1", -1e-6, 1.0 + 1e-6, "Na inactivation"),
    Var("n", "1", -1e-6, 1.0 + 1e-6, "K activation"),
    Var("mc", "1", -1e-6, 1.0 + 1e-6, "N-type Ca channel gate"),
    Var("c", "nM", 0.0, 1e6, "bouton cytosolic Ca"),
    Var("cer", "nM", 0.0, 1e8, "bouton ER Ca"),
    Var("ip3", "nM", 0.0, 1e6, "bouton IP3"),
    Var("q", "1", -1e-6, 1.0 + 1e-6, "bouton IP3R gate"),
)


def hh_rates(v: torch.Tensor):
    """HH rate functions (1/ms) at ``v`` (mV), rest -70 mV."""
    am = 0.1 * vtrap(-v - 45.0, 10.0)
    bm = 4.0 * torch.exp((-v - 70.0) / 18.0)
    ah = 0.07 * torch.exp((-v - 70.0) / 20.0)
    bh = 1.0 / (torch.exp((-v - 40.0) / 10.0) + 1.0)
    an = 0.01 * vtrap(-v - 60.0, 10.0)
    bn = 0.125 * torch.exp((-v - 70.0) / 80.0)
    return am, bm, ah, bh, an, bn


def hh_steady(v: torch.Tensor):
    """Gate fixed points ``(m, h, n)`` at ``v``."""
    am, bm, ah, bh, an, bn = hh_rates(v)
    return am / (am + bm), ah / (ah + bh), an / (an + bn)


def _ca_gate_exp(v, P):
    """exp((V_half - V)/k_Ca) of the N-type gate (``P``: ``neuron`` parameters)."""
    return torch.exp((P.v_half - v) / P.k_ca)


def ca_gate_steady(v, P):
    """N-type gate fixed point m_c,inf(V) = 1/(1 + exp((V_half - V)/k_Ca)) at ``v`` (mV)."""
    return 1.0 / (1.0 + _ca_gate_exp(v, P))


def gate_fixed_points(v, P) -> dict:
    """Fixed points ``{m, h, n, mc}`` of every bouton gate at ``v`` (mV) for the ``neuron`` parameters
    ``P``: the zeros of their drifts ``a - b x`` in :func:`bouton_drift`."""
    m, h, n = hh_steady(v)
    return {"m": m, "h": h, "n": n, "mc": ca_gate_steady(v, P)}


def flux_factor(P) -> float:
    """S/(2 F Vol): uA/cm^2 -> nM/ms for a spherical bouton of radius ``r_bouton`` (cm)."""
    r = P.r_bouton
    surface = 4.0 * math.pi * r * r  # cm^2
    volume = 1e-3 * (4.0 / 3.0) * math.pi * r**3  # L
    return surface / (2.0 * P.faraday * volume) * 1e6 * 1e-6  # uA -> A (1e-6), M/s -> nM/ms (1e6)


def membrane(v, m, h, n, P, i_app, extra_g=None, extra_ge=None):
    """``(a, b)`` of the membrane potential: C dV/dt = I_app + sum g E - (sum g) V."""
    g_na = P.g_na * m**3 * h
    g_k = P.g_k * n**4
    g_tot = g_na + g_k + P.g_l
    ge_tot = g_na * P.e_na + g_k * P.e_k + P.g_l * P.e_l
    if extra_g is not None:
        g_tot = g_tot + extra_g
        ge_tot = ge_tot + extra_ge
    return (i_app + ge_tot) / P.c_m, g_tot / P.c_m + 0.0 * v


def bouton_drift(s, P, i_app, glu_drive, gaba_drive, extra_g=None, extra_ge=None):
    """``(a, b)`` of every bouton state.

    ``s``: bouton rows (v, m, h, n, mc, c, cer, ip3, q); ``P``: ``neuron`` parameters;
    ``i_app`` (uA/cm^2); ``glu_drive``/``gaba_drive`` (mM) drive IP3 production;
    ``extra_g``/``extra_ge``: extra membrane conductance and conductance x reversal terms
    (mS/cm^2, mS/cm^2 mV) that enter dV/dt as -g (V - E) (the authors' receptor back-coupling).
    """
    v = s.v
    am, bm, ah, bh, an, bn = hh_rates(v)
    out = {
        "v": membrane(v, s.m, s.h, s.n, P, i_app, extra_g, extra_ge),
        "m": (am, am + bm),
        "h": (ah, ah + bh),
        "n": (an, an + bn),
        "mc": (1.0 / (P.tau_mc * (1.0 + _ca_gate_exp(v, P))), 1.0 / P.tau_mc + 0.0 * v),  # (m_c,inf - m_c)/tau
    }
    c, cer, p = s.c, s.cer, s.ip3
    f = flux_factor(P)
    i_ca = P.p_ca * P.rho_ca * s.mc**2 * (v - P.v_ca)
    i_pmca = P.i_pmca * c * c / (c * c + P.k_pump**2)
    i_leak = P.g_leak_ca * (v - P.v_ca)
    minf = p / (p + P.d1)
    ninf = c / (c + P.d5)
    j_ip3r = P.c1 * P.v1 * (minf * ninf * s.q) ** 3 * (c - cer)
    j_erleak = P.c1 * P.v2 * (c - cer)
    j_serca = P.v3 * c * c / (c * c + P.k3**2)
    zero = torch.zeros_like(c)
    out["c"] = (-(i_ca + i_pmca + i_leak) * f - j_ip3r - j_erleak - j_serca, zero)
    out["cer"] = ((j_ip3r + j_erleak + j_serca) / P.c1, zero)
    q_open = P.a2 * P.d2 * (p + P.d1) / (p + P.d3)
    out["q"] = (q_open, q_open + P.a2 * c)
    production = P.v_glu * hill(glu_drive, P.k_glu, P.n_glu) + P.v_gaba * hill(gaba_drive, P.k_gaba, P.n_gaba)
    out["ip3"] = (P.k_ip3 * P.p_rest + production, P.k_ip3 + zero)
    return out
