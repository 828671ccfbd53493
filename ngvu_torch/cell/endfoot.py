"""Astrocyte endfoot ions, width and BK channel, and perivascular K+ (Ostby et al. 2009 as used by
Dormanns et al. 2015; the part the authors' code keeps, plus the Dormanns 2015 neuronal K+ input).

States: astrocyte width R_k (um), ion amounts N_X = [X] x width (mM um = 1e-3 uM m) for Na, K,
HCO3, Cl in the astrocyte (k) and Na, K, HCO3 in the synaptic cleft (s); perivascular K+ K_p (uM);
endfoot BK open probability w_k. Fluxes are computed in the code units (uM m/s, V)::

    [X] = N_X / width (width R_k, or R_s = R_tot - R_k; a non-positive value -> 1e-180 uM)
    N_Cl_s = N_Na_s + N_K_s - N_HCO3_s                               (electroneutrality)
    E_X = RT/(z_X F) ln([X]_s/[X]_k),  E_NBC = -RT/F ln([Na]_s [HCO3]_s^2 / ([Na]_k [HCO3]_k^2)),
    E_BK = RT/F ln(K_p/[K]_k)
    J_NaK = J_NaK_max Hill([Na]_k, K_Na_k, 1.5) Hill([K]_s, K_K_s, 1)
    v_k = (sum g_X E_X - J_NaK F/1000 + g_BK w_k E_BK)/(sum g_X + g_BK w_k)        (algebraic)
    J_X = 1000 g_X/F (v_k - E_X),  J_BK = 1000 g_BK/F w_k (v_k - E_BK),  g_BK = G_BK/A_ef
    J_KCC1 = u(t) 1000 RT g_KCC1/F^2 ln([K]_s[Cl]_s/([K]_k[Cl]_k)),
    J_NKCC1 = u(t) 1000 RT g_NKCC1/F^2 ln([K]_s[Na]_s[Cl]_s^2/([K]_k[Na]_k[Cl]_k^2))
    dR_k/dt  = L_p (sum_k [X] - sum_s [X] + X_k/R_k)
    dN_Na_k  = -J_Na - 3 J_NaK + J_NKCC1 + J_NBC,   dN_K_k = -J_K + 2 J_NaK + J_NKCC1 + J_KCC1 - J_BK
    dN_HCO3_k = 2 J_NBC,  dN_Cl_k = dN_Na_k + dN_K_k - dN_HCO3_k
    dN_Na_s = -k_C f(t) - dN_Na_k,  dN_K_s = k_C f(t) - dN_K_k + b J_BK,  dN_HCO3_s = -dN_HCO3_k
    dK_p/dt  = J_BK/(VR_pa R_k) + J_KIR/VR_ps - R_decay (K_p - K_p_min)
    dw_k/dt  = psi_w cosh((v_k + v_6)/(2 v_4)) (0.5 (1 + tanh((v_k + v_6)/v_4)) - w_k)

f(t) is the neuronal K+ input and u(t) in [0, 1] the co-transporter gate of the Dormanns 2015
protocol (both 0 in the paper and seed presets). ``R_decay`` = 0 gives the Dormanns/authors' perivascular
space without a decay term; b (``bk_cleft``) = 1 is the envy-you NO_pathway variant.
"""

from __future__ import annotations

import torch

from ..integrate.gates import hill
from ..state import StateSchema, Var

SCHEMA = StateSchema([
    Var("r_k", "um", 1e-6, 1.0, "astrocyte compartment width"),
    Var("n_na_k", "mM um", -1e3, 1e3, "astrocyte Na amount"),
    Var("n_k_k", "mM um", -1e3, 1e3, "astrocyte K amount"),
    Var("n_hco3_k", "mM um", -1e3, 1e3, "astrocyte HCO3 amount"),
    Var("n_cl_k", "mM um", -1e3, 1e3, "astrocyte Cl amount"),
    Var("n_na_s", "mM um", -1e3, 1e3, "synaptic-cleft Na amount"),
    Var("n_k_s", "mM um", -1e3, 1e3, "synaptic-cleft K amount"),
    Var("n_hco3_s", "mM um", -1e3, 1e3, "synaptic-cleft HCO3 amount"),
    Var("k_p", "uM", 0.0, 2e5, "perivascular K+"),
    Var("w_k", "1", 0.0, 1.0, "endfoot BK open probability"),
])

AMOUNT_TO_CODE = 1e-3  # 1 mM um = 1e-3 uM m (the code's amount unit)
UNITCON = 1e3  # the code's mV/V, uM/mM factor


def _conc(n_mm_um, width_um):
    """Concentration (uM) of an amount (mM um) in a width (um); non-positive -> 1e-180 (negCheck)."""
    c = n_mm_um * 1e3 / width_um
    return torch.where(c > 0, c, torch.full_like(c, 1e-180))


def rates(s, q, j_kir, k_input, cotransport):
    """Derivatives of :data:`SCHEMA` rows (per second) given the SMC KIR flux ``j_kir`` (uM/s), the
    neuronal K+ input ``k_input`` (dimensionless f(t)) and the co-transporter gate ``cotransport``."""
    rt_f = q["R_gas"] * q["Temp"] / q["Farad"]
    r_k = s["r_k"]
    r_s = q["R_tot"] * 1e6 - r_k
    na_k, k_k = _conc(s["n_na_k"], r_k), _conc(s["n_k_k"], r_k)
    hco3_k, cl_k = _conc(s["n_hco3_k"], r_k), _conc(s["n_cl_k"], r_k)
    na_s, k_s = _conc(s["n_na_s"], r_s), _conc(s["n_k_s"], r_s)
    hco3_s = _conc(s["n_hco3_s"], r_s)
    cl_s = _conc(s["n_na_s"] + s["n_k_s"] - s["n_hco3_s"], r_s)
    e_na = rt_f * torch.log(na_s / na_k)
    e_k = rt_f * torch.log(k_s / k_k)
    e_cl = -rt_f * torch.log(cl_s / cl_k)
    e_nbc = -rt_f * torch.log(na_s * hco3_s**2 / (na_k * hco3_k**2))
    e_bk = rt_f * torch.log(s["k_p"] / k_k)
    j_nak = q["J_NaK_max"] * hill(na_k, q["K_Na_k"], 1.5) * hill(k_s, q["K_K_s"], 1.0)
    g_bk = q["G_BK_k"] * 1e-12 / q["A_ef_k"] * s["w_k"]
    g_na, g_k, g_cl, g_nbc = q["g_Na_k"], q["g_K_k"], q["g_Cl_k"], q["g_NBC_k"]
    v_k = (g_na * e_na + g_k * e_k + g_cl * e_cl + g_nbc * e_nbc - j_nak * q["Farad"] / UNITCON + g_bk * e_bk) / (
        g_na + g_k + g_cl + g_nbc + g_bk)
    to_flux = UNITCON / q["Farad"]
    j_na, j_k = g_na * to_flux * (v_k - e_na), g_k * to_flux * (v_k - e_k)
    j_nbc, j_bk = g_nbc * to_flux * (v_k - e_nbc), g_bk * to_flux * (v_k - e_bk)
    cot = cotransport * rt_f * UNITCON / q["Farad"]
    j_kcc1 = cot * q["g_KCC1_k"] * torch.log(k_s * cl_s / (k_k * cl_k))
    j_nkcc1 = cot * q["g_NKCC1_k"] * torch.log(k_s * na_s * cl_s**2 / (k_k * na_k * cl_k**2))
    d_na_k = -j_na - 3.0 * j_nak + j_nkcc1 + j_nbc
    d_k_k = -j_k + 2.0 * j_nak + j_nkcc1 + j_kcc1 - j_bk
    d_hco3_k = 2.0 * j_nbc
    k_in = q["k_C"] * k_input
    to_amount = 1.0 / AMOUNT_TO_CODE
    r_k_m = r_k * 1e-6
    v_kw = (v_k * UNITCON + q["v_6"]) / q["v_4"]  # v in mV
    return {
        "r_k": q["L_p"] * (na_k + k_k + cl_k + hco3_k - na_s - k_s - cl_s - hco3_s + q["X_k"] / r_k_m) * 1e6,
        "n_na_k": d_na_k * to_amount,
        "n_k_k": d_k_k * to_amount,
        "n_hco3_k": d_hco3_k * to_amount,
        "n_cl_k": (d_na_k + d_k_k - d_hco3_k) * to_amount,
        "n_na_s": (-k_in - d_na_k) * to_amount,
        "n_k_s": (k_in - d_k_k + q["bk_cleft"] * j_bk) * to_amount,
        "n_hco3_s": -d_hco3_k * to_amount,
        "k_p": j_bk / (q["VR_pa"] * r_k_m) + j_kir / q["VR_ps"] - q["R_decay"] * (s["k_p"] - q["K_p_min"]),
        "w_k": q["psi_w"] * torch.cosh(v_kw / 2.0) * (0.5 * (1.0 + torch.tanh(v_kw)) - s["w_k"]),
    }
