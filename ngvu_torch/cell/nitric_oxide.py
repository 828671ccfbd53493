"""Nitric-oxide pathway of Dormanns et al. 2016 (J Theor Biol 394:1) with the sGC/cGMP kinetics of
Yang et al. 2005: neuronal NMDA Ca influx -> CaM -> nNOS -> NO in neuron (n), astrocyte (k), SMC (i)
and EC (j); eNOS from EC Ca and wall shear stress; cGMP shifting the SMC BK activation.

Units: uM, s, um; potentials in mV, the NMDA current in fA (pS mV). Glutamate input in mM
(cleft, time-averaged over the slow step; x1000 to uM)::

    w_X = Glu/(K_mX + Glu),  I_Ca = -s_N 4 v_n G_M (P_Ca/P_M)(Ca_ex/M) / (1 + e^{alpha_v (v_n + beta_v)})
                                   x e^{2 v_n F/RT} / (1 - e^{2 v_n F/RT})      (fA per open receptor)
    dCa_n/dt = I_Ca (n_A w_A + n_B w_B)/(2 F V_spine)/(1 + lambda)^b - k_ex (Ca_n - Ca_rest)/(1 + lambda)
             (linear in Ca_n with Glu held: solved exactly over a step, ca_n_exact)
    CaM = Ca_n/m_c = phi/phi',  phi = 1 + Q1 Ca + Q1 Q2 Ca^2 + Q1 Q2 Q3 Ca^3 + Q1 Q2 Q3 Q4 Ca^4   (Adair)
    dnNOS/dt = V_maxNOS CaM/(K_actNOS + CaM) - mu2_n nNOS
    dNO_n/dt = nNOS V_NOn O2_n/(K_mO2_n + O2_n) LArg/(K_mArg + LArg) + (NO_k - NO_n)/tau_nk - k_O2 NO_n^2 O2_n
    dNO_k/dt = (NO_n - NO_k)/tau_nk + (NO_i - NO_k)/tau_ki - k_O2 NO_k^2 O2_k
    dNO_i/dt = (NO_k - NO_i)/tau_ki + (NO_j - NO_i)/tau_ij - k_dno NO_i
    deNOS/dt = gam K_dis Ca_j/(K_eNOS + Ca_j) + (1 - gam) g_max F_wss - mu2_j eNOS
    dNO_j/dt = eNOS V_NOj O2_j/(K_mO2_j + O2_j) LArg/(K_mArg + LArg) + (NO_i - NO_j)/tau_ij - k_O2 NO_j^2 O2_j
               - 4 D NO_j / r_l^2,   r_l = r_l_fixed + lumen_radius_scale R
    tau_xy = x_xy^2/(2 D)  (Einstein-Smoluchowski)
    W = W_0 (tau_w + sqrt(16 delta^2 + tau_w^2) - 4 delta)^2 / (tau_w + sqrt(16 delta^2 + tau_w^2)),
    F_wss = 1/(1 + alp e^{-W}) - 1/(1 + alp),   tau_w = wss + f_R R dP/L
    dE_b/dt  = -k1 E_b NO_i + k_1 E_6c + k4 E_5c,   E_5c = 1 - E_b - E_6c,   k4 = C_4 cGMP^m
    dE_6c/dt = k1 E_b NO_i - (k_1 + k2) E_6c - k3 E_6c NO_i
    dcGMP/dt = V_max_sGC E_5c - k_pde cGMP^2/(K_m_pde + cGMP)
    c_w = 1/(eps + alpha e^{gamma cGMP})         (SMC BK Ca shift, uM; smc_ec.bk_activation)

Authors'-code variants, each a 0/1 parameter: ``nmda_sign`` = -1 (no leading minus sign, so glutamate
lowers Ca_n), ``buffer_influx`` = 0 (only extrusion buffered), ``pde_linear`` = 1 (K_m_pde x cGMP:
k_pde/K_m_pde cGMP), ``wss_typos`` = 1 (tau_w for tau_w^2 under the first root, -tau_w^2 under the
second), ``lumen_radius_scale`` = 1e-6 (R in m with D in um^2/s: a ~1e15 /s sink). With Ca_n < 0
(seed) CaM has a pole at CaM = -K_actNOS; a member that crosses it leaves the nNOS range and is
flagged by the status check.
"""

from __future__ import annotations

import numpy as np
import torch

from ..state import StateSchema, Var

SCHEMA = StateSchema([
    Var("ca_n", "uM", -float("inf"), 1e3, "neuronal (spine) Ca of the NO model (negative in the seed preset)"),
    Var("nnos", "uM", 0.0, 1e3, "activated nNOS"),
    Var("no_n", "uM", 0.0, 1e3, "NO in the neuron"),
    Var("no_k", "uM", 0.0, 1e3, "NO in the astrocyte"),
    Var("no_smc", "uM", 0.0, 1e3, "NO in the SMC"),
    Var("no_ec", "uM", -1e-9, 1e3, "NO in the EC"),
    Var("cgmp_smc", "uM", 0.0, 1e3, "cGMP in the SMC"),
    Var("enos", "uM", 0.0, 1e3, "activated eNOS"),
    Var("e_b", "1", 0.0, 1.0, "basal sGC fraction"),
    Var("e_6c", "1", 0.0, 1.0, "6-coordinate NO-sGC fraction"),
])


def bk_shift(cgmp, q):
    """c_w (uM): Ca translation of the SMC BK activation by cGMP."""
    return 1.0 / (q["bk_eps"] + torch.exp(torch.log(q["bk_alpha"]) + q["bk_gamma"] * cgmp))


def nmda_current(glu_um, q, farad, r_gas):
    """Total NMDA Ca current (fA) of the receptors open at glutamate ``glu_um`` (uM)."""
    x = torch.exp(2.0 * q["v_n"] * 1e-3 * farad / (r_gas * q["T_nmda"]))
    per_open = (-q["nmda_sign"] * 4.0 * q["v_n"] * q["G_M"] * q["P_Ca_P_M"] * q["Ca_ex"] / q["M_mono"]
                / (1.0 + torch.exp(q["alpha_v"] * (q["v_n"] + q["beta_v"]))) * x / (1.0 - x))
    return per_open * (q["n_NR2A"] * glu_um / (q["K_mA"] + glu_um) + q["n_NR2B"] * glu_um / (q["K_mB"] + glu_um))


def ca_n_drive(q, glu_mm, farad, r_gas):
    """``(a, k)`` of the neuronal Ca row, dCa_n/dt = a - k Ca_n, at cleft glutamate ``glu_mm`` (mM):
    a = I_Ca (n_A w_A + n_B w_B)/(2 F V_spine)/(1 + lambda)^b + k_ex Ca_rest/(1 + lambda) (uM/s) and
    k = k_ex/(1 + lambda) (1/s, 76 /s for the coded constants: a 13-ms relaxation). Nothing else enters, so with
    the glutamate held over a step the row is linear with constant coefficients (:func:`ca_n_exact`)."""
    lam = 1.0 + q["lambda_buf"]
    influx = nmda_current(glu_mm * 1e3, q, farad, r_gas) / (2.0 * farad * q["V_spine"])
    decay = q["k_ex"] / lam
    return influx / lam ** q["buffer_influx"] + decay * q["Ca_rest_n"], decay


def ca_n_exact(ca_n, drive, decay, h):
    """Neuronal Ca (uM) after ``h`` s of dCa_n/dt = a - k Ca_n (:func:`ca_n_drive`) held:
    Ca_n + (a/k - Ca_n)(1 - e^{-k h}), and Ca_n + a h where k = 0."""
    relax = -torch.expm1(-decay * h)
    safe = torch.where(decay > 0.0, decay, torch.ones_like(decay))
    return torch.where(decay > 0.0, ca_n + (drive / safe - ca_n) * relax, ca_n + drive * h)


def _calmodulin(ca, q):
    q1, q12 = q["Q_1"], q["Q_1"] * q["Q_2"]
    q123 = q12 * q["Q_3"]
    q1234 = q123 * q["Q_4"]
    phi = 1.0 + q1 * ca + q12 * ca**2 + q123 * ca**3 + q1234 * ca**4
    dphi = q1 + 2.0 * q12 * ca + 3.0 * q123 * ca**2 + 4.0 * q1234 * ca**3
    return phi / dphi


def nnos_pole(q) -> float:
    """Neuronal Ca (uM) of the first pole below 0 of the nNOS activation V CaM/(K_actNOS + CaM)
    = V phi/(phi + K_actNOS phi'): the largest negative real root of phi + K phi' whose residue
    V phi/(phi + K phi')' is not negligible (-inf if none). Roots glued to a zero of phi' (near -2.8e-6 uM
    for the coded Adair constants; residue ~1e-12) are skipped: a solver steps over them, as the authors'
    did; the one that matters is near -0.371 uM (CaM ~ Ca_n/4 = -K_actNOS). Only a negative Ca_n (seed
    NMDA sign) can reach it; the status check flags a member that does."""
    q1, q2, q3, q4, k, v = (q[n] for n in ("Q_1", "Q_2", "Q_3", "Q_4", "K_actNOS", "V_maxNOS"))
    phi = np.polynomial.Polynomial([1.0, q1, q1 * q2, q1 * q2 * q3, q1 * q2 * q3 * q4])
    num = phi + k * phi.deriv()
    poles = [r.real for r in num.roots() if abs(r.imag) <= 1e-9 * abs(r) and r.real < 0
             and abs(v * phi(r.real) / num.deriv()(r.real)) > 1e-9 * max(v, 1e-300)]
    return max(poles) if poles else -float("inf")


def shear_activation(tau_w, q):
    """F_wss (-) from the wall shear stress ``tau_w`` (Pa)."""
    d16 = 16.0 * q["delta_wss"] ** 2
    t = q["wss_typos"]
    num = tau_w + torch.sqrt(d16 + torch.where(t > 0.5, tau_w, tau_w**2)) - 4.0 * q["delta_wss"]
    w = q["W_0"] * num**2 / (tau_w + torch.sqrt(d16 + (1.0 - 2.0 * t) * tau_w**2))
    return 1.0 / (1.0 + q["alp"] * torch.exp(-w)) - 1.0 / (1.0 + q["alp"])


def rates(s, q, glu_mm, ca_ec, radius_um, wss_pa, farad, r_gas):
    """Derivatives of :data:`SCHEMA` rows (per second)."""
    ca_n = s["ca_n"]
    drive, decay = ca_n_drive(q, glu_mm, farad, r_gas)
    cam = _calmodulin(ca_n, q)
    two_d = 2.0 * q["D_cNO"]
    tau_nk, tau_ki, tau_ij = q["x_nk"] ** 2 / two_d, q["x_ki"] ** 2 / two_d, q["x_ij"] ** 2 / two_d
    no_n, no_k, no_i, no_j = s["no_n"], s["no_k"], s["no_smc"], s["no_ec"]
    prod_n = q["V_max_NO_n"] * q["O2_n"] / (q["K_mO2_n"] + q["O2_n"]) * q["LArg_n"] / (q["K_mArg_n"] + q["LArg_n"])
    prod_j = q["V_NOj_max"] * q["O2_j"] / (q["K_mO2_j"] + q["O2_j"]) * q["LArg_j"] / (q["K_mArg_j"] + q["LArg_j"])
    r_l = q["r_l_fixed"] + q["lumen_radius_scale"] * radius_um
    tau_w = wss_pa + q["wss_radius_factor"] * radius_um * 1e-6 * q["dP_over_L"]
    cgmp, e_b, e_6c = s["cgmp_smc"], s["e_b"], s["e_6c"]
    e_5c = 1.0 - e_b - e_6c
    k4 = q["C_4"] * cgmp ** q["m_cGMP"]
    pde = q["k_pde"] * cgmp * ((1.0 - q["pde_linear"]) * cgmp / (q["K_m_pde"] + cgmp) + q["pde_linear"] / q["K_m_pde"])
    g = q["gam_eNOS"]
    return {
        "ca_n": drive - decay * ca_n,
        "nnos": q["V_maxNOS"] * cam / (q["K_actNOS"] + cam) - q["mu2_n"] * s["nnos"],
        "no_n": s["nnos"] * prod_n + (no_k - no_n) / tau_nk - q["k_O2"] * no_n**2 * q["O2_n"],
        "no_k": (no_n - no_k) / tau_nk + (no_i - no_k) / tau_ki - q["k_O2"] * no_k**2 * q["O2_k"],
        "no_smc": (no_k - no_i) / tau_ki + (no_j - no_i) / tau_ij - q["k_dno"] * no_i,
        "no_ec": (s["enos"] * prod_j + (no_i - no_j) / tau_ij - q["k_O2"] * no_j**2 * q["O2_j"]
                  - 4.0 * q["D_cNO"] * no_j / r_l**2),
        "cgmp_smc": q["V_max_sGC"] * e_5c - pde,
        "enos": g * q["K_dis"] * ca_ec / (q["K_eNOS"] + ca_ec) + (1.0 - g) * q["g_max"] * shear_activation(tau_w, q)
        - q["mu2_j"] * s["enos"],
        "e_b": -q["k1"] * e_b * no_i + q["k_1"] * e_6c + k4 * e_5c,
        "e_6c": q["k1"] * e_b * no_i - (q["k_1"] + q["k2"]) * e_6c - q["k3"] * e_6c * no_i,
    }
