"""Smooth muscle cell (SMC, index i) and endothelial cell (EC, index j): Koenigsberger et al. 2006
as used by Dormanns et al. 2015/2016, with the Filosa-fitted KIR channel, stretch-activated channels,
hetero-cellular gap junctions and Ca buffering.

Units: uM, mV, s (EC currents in pS mV = fA, divided by C_m in pF give mV/s).

SMC::

    dCa_i/dt = J_Ca,coup + rho_i (J_IP3 - J_SRup + J_CICR - J_extr + J_leak - J_VOCC + J_NaCa + f_s J_str)
    ds_i/dt  = J_SRup - J_CICR - J_leak
    dv_i/dt  = V_coup + gamma_i (-J_NaK - J_Cl - 2 J_VOCC - J_NaCa - J_BK - J_str - J_KIR)
    dw_i/dt  = lambda_i (K_act - w_i),  K_act = (Ca_i + c_w)^2 / ((Ca_i + c_w)^2 + beta_i e^{-(v_i - v_Ca3)/R_K})
    dI_i/dt  = J_IP3,coup - k_d I_i

with J_IP3 = F I^2/(K_r^2 + I^2), J_SRup = B c^2/(c_b^2 + c^2) min(1, Ca_i/c) (c = Ca_i, or the
astrocytic Ca when ``uptake_astro`` = 1: arXiv:2504.02540 Sec. 3.4; the factor min(1, Ca_i/c) is 1
unless the astrocytic Ca exceeds the SMC Ca, where the text's flux would stay finite as Ca_i -> 0 and
drive the SMC Ca negative: there the pump becomes first order in its substrate), J_CICR = C s^2/(s_c^2 + s^2) Ca^4/(c_c^4 + Ca^4),
J_extr = D Ca (1 + (v - v_d)/R_d), J_VOCC = G_Ca (v - v_Ca1)/(1 + e^{-(v - v_Ca2)/R_Ca}),
J_NaCa = G_NaCa Ca/(Ca + c_NaCa)(v - v_NaCa), J_Cl = G_Cl (v - v_Cl), J_BK = G_K w (v - v_K),
J_str = G_str/(1 + e^{-alpha (p R/h - sigma_0)}) (v - E_SAC) (p in mmHg) and the KIR flux
J_KIR = F_KIR/gamma_i e^{z_5 v + z_3 K_p - z_4} (v - z_1 K_p + z_2) (K_p perivascular K+, uM).
The stretch term enters dCa with a + sign, as in the Dormanns and the authors' codes.

EC::

    dCa_j/dt = -J_Ca,coup + rho_j (J_IP3 - J_ERup + J_CICR - J_extr + J_leak + J_cat + J_0 + J_str)
    ds_j/dt  = J_ERup - J_CICR - J_leak
    dv_j/dt  = -(J_K + J_R)/C_m - V_coup
    dI_j/dt  = J_PLC - k_d I_j - J_IP3,coup

J_cat = G_cat (E_Ca - v) (1 + tanh((log10 Ca - m3cat)/m4cat))/2, J_K = G_tot (v - v_K)(BK + SK) with
BK = 0.2 (1 + tanh(((L - c)(v - b) - a1)/(m3b (v + a2 (L - c) - b)^2 + m4b))), SK = 0.3 (1 + tanh((L - m3s)/m4s)),
L = log10(Ca_j / uM), J_R = G_R (v - v_rest). Coupling: V_coup = -G_coup (v_i - v_j),
J_Ca,coup = -P_Ca (Ca_i - Ca_j), J_IP3,coup = -P_IP3 (I_i - I_j). Buffering factor
rho = (K_d + Ca)^2/((K_d + Ca)^2 + K_d B_T) (B_T = 0: rho = 1, as in all published runs).
"""

from __future__ import annotations

import torch

from ..integrate.gates import hill
from ..state import StateSchema, Var

SCHEMA = StateSchema([
    Var("ca_smc", "uM", 0.0, 100.0, "SMC cytosolic Ca"),
    Var("s_smc", "uM", 0.0, 1e4, "SMC sarcoplasmic-reticulum Ca"),
    Var("v_smc", "mV", -200.0, 200.0, "SMC membrane potential"),
    Var("w_smc", "1", 0.0, 1.0, "SMC BK open probability"),
    Var("ip3_smc", "uM", 0.0, 1e3, "SMC IP3"),
    Var("ca_ec", "uM", 0.0, 100.0, "EC cytosolic Ca"),
    Var("s_ec", "uM", 0.0, 1e4, "EC endoplasmic-reticulum Ca"),
    Var("v_ec", "mV", -200.0, 200.0, "EC membrane potential"),
    Var("ip3_ec", "uM", 0.0, 1e3, "EC IP3"),
])


def _buffer(ca, k_d, b_t):
    return (k_d + ca) ** 2 / ((k_d + ca) ** 2 + k_d * b_t)


def kir_flux(v, k_p, q):
    """KIR flux (uM/s) at SMC potential ``v`` (mV) and perivascular K+ ``k_p`` (uM)."""
    g_kir = torch.exp(q["z_5"] * v + q["z_3"] * k_p - q["z_4"])
    return q["F_KIR_i"] / q["gamma_i"] * g_kir * (v - (q["z_1"] * k_p - q["z_2"]))


def bk_activation(ca, v, c_w, q):
    """Steady-state SMC BK open probability K_act with the cGMP shift ``c_w`` (uM)."""
    cc = (ca + c_w) ** 2
    return cc / (cc + q["beta_i"] * torch.exp(-(v - q["v_Ca3_i"]) / q["R_K_i"]))


def rates(s, q, k_p, stress_mmhg, ca_astro, c_w):
    """Derivatives of :data:`SCHEMA` rows and the KIR flux.

    ``s``: state rows by name; ``q``: parameters by short name; ``stress_mmhg`` = p R/h (mmHg);
    ``ca_astro``: astrocytic Ca (uM); ``c_w``: BK Ca shift from cGMP (uM).
    Returns ``(d, j_kir)`` with ``d`` a dict of derivatives (per second).
    """
    ca, sr, v, w, ip3 = s["ca_smc"], s["s_smc"], s["v_smc"], s["w_smc"], s["ip3_smc"]
    caj, erj, vj, ip3j = s["ca_ec"], s["s_ec"], s["v_ec"], s["ip3_ec"]
    stretch_open = 1.0 / (1.0 + torch.exp(-q["alpha_stretch"] * (stress_mmhg - q["sigma_0"])))
    # --- SMC
    c_up = ca + q["uptake_astro"] * (ca_astro - ca)
    j_ip3 = q["F_i"] * hill(ip3, q["K_r_i"], 2)
    # substrate limit: the SMC pump cannot move more Ca than the SMC has (only acts where c_up > Ca_i)
    j_up = q["B_i"] * hill(c_up, q["c_b_i"], 2) * torch.clamp(ca / c_up.clamp_min(1e-12), max=1.0)
    j_cicr = q["C_i"] * hill(sr, q["s_c_i"], 2) * hill(ca, q["c_c_i"], 4)
    j_extr = q["D_i"] * ca * (1.0 + (v - q["v_d"]) / q["R_d_i"])
    j_leak = q["L_i"] * sr
    j_vocc = q["G_Ca_i"] * (v - q["v_Ca1_i"]) / (1.0 + torch.exp(-(v - q["v_Ca2_i"]) / q["R_Ca_i"]))
    j_naca = q["G_NaCa_i"] * ca / (ca + q["c_NaCa_i"]) * (v - q["v_NaCa_i"])
    j_cl = q["G_Cl_i"] * (v - q["v_Cl_i"])
    j_bk = q["G_K_i"] * w * (v - q["v_K_i"])
    j_str = q["G_stretch"] * stretch_open * (v - q["E_SAC"])
    j_kir = kir_flux(v, k_p, q)
    ca_coup = -q["P_Ca"] * (ca - caj)
    v_coup = -q["G_coup"] * (v - vj)
    ip3_coup = -q["P_IP3"] * (ip3 - ip3j)
    rho_i = _buffer(ca, q["K_d_buf"], q["B_T_i"])
    d = {
        "ca_smc": ca_coup + rho_i * (j_ip3 - j_up + j_cicr - j_extr + j_leak - j_vocc + j_naca
                                     + q["stretch_smc_fraction"] * j_str),
        "s_smc": j_up - j_cicr - j_leak,
        "v_smc": v_coup + q["gamma_i"] * (-q["F_NaK_i"] - j_cl - 2.0 * j_vocc - j_naca - j_bk - j_str - j_kir),
        "w_smc": q["lambda_i"] * (bk_activation(ca, v, c_w, q) - w),
        "ip3_smc": ip3_coup - q["k_d_i"] * ip3,
    }
    # --- EC
    log_ca = torch.log10(caj)
    j_ip3j = q["F_j"] * hill(ip3j, q["K_r_j"], 2)
    j_upj = q["B_j"] * hill(caj, q["c_b_j"], 2)
    j_cicrj = q["C_j"] * hill(erj, q["s_c_j"], 2) * hill(caj, q["c_c_j"], 4)
    j_cat = q["G_cat_j"] * (q["E_Ca_j"] - vj) * 0.5 * (1.0 + torch.tanh((log_ca - q["m_3_cat_j"]) / q["m_4_cat_j"]))
    lc = log_ca - q["c_j"]
    bk = q["BK_prefactor_j"] * (1.0 + torch.tanh(
        (lc * (vj - q["b_j"]) - q["a_1_j"]) / (q["m_3b_j"] * (vj + q["a_2_j"] * lc - q["b_j"]) ** 2 + q["m_4b_j"])))
    sk = q["SK_prefactor_j"] * (1.0 + torch.tanh((log_ca - q["m_3s_j"]) / q["m_4s_j"]))
    j_k = q["G_tot_j"] * (vj - q["v_K_j"]) * (bk + sk)
    j_r = q["G_R_j"] * (vj - q["v_rest_j"])
    j_strj = q["G_stretch"] * stretch_open * (vj - q["E_SAC"])
    rho_j = _buffer(caj, q["K_d_buf"], q["B_T_j"])
    d |= {
        "ca_ec": -ca_coup + rho_j * (j_ip3j - j_upj + j_cicrj - q["D_j"] * caj + q["L_j"] * erj + j_cat
                                     + q["J_0_j"] + j_strj),
        "s_ec": j_upj - j_cicrj - q["L_j"] * erj,
        "v_ec": -(j_k + j_r) / q["C_m_j"] - v_coup,
        "ip3_ec": q["J_PLC"] - q["k_d_j"] * ip3j - ip3_coup,
    }
    return d, j_kir
