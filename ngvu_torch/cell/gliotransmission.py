"""Astrocytic gliotransmitter release: three Bertram-type Ca gates, a release threshold and
Tsodyks-Markram pools for astrocytic Glu and GABA (Bertram et al. 1996, J Neurophysiol 75:1919, as
refitted by Tewari & Majumdar 2012). Units: ms, nM, mM.

    dO_j/dt = k_j+ C (1 - O_j) - k_j- O_j          (Kd_j = k_j-/k_j+ ~ 108, 400, 800 nM;
                                                     closure times 1/k_j- = 2.5 s, 1 s, 0.1 s)
    f_a = H(C - C_thresh) O1 O2 O3                  (release rate, 1/ms; H(0) = 1/2)
    dR_a/dt = I_a/tau_rec - f_a R_a,  dE_a/dt = f_a R_a - E_a/tau_inact,  I_a = 1 - R_a - E_a
    dg_a/dt = n_a g_a,v E_a - g_a,c g_a             (astrocytic, extra-synaptic transmitter)
"""

from __future__ import annotations

import torch

from ..state import Var

STATES = (
    Var("o1", "1", -1e-6, 1.0 + 1e-6, "release gate 1"),
    Var("o2", "1", -1e-6, 1.0 + 1e-6, "release gate 2"),
    Var("o3", "1", -1e-6, 1.0 + 1e-6, "release gate 3"),
    Var("glu_R", "1", -1e-6, 1.0 + 1e-6, "releasable SLMV resources (Glu)"),
    Var("glu_E", "1", -1e-6, 1.0 + 1e-6, "effective SLMV resources (Glu)"),
    Var("gaba_R", "1", -1e-6, 1.0 + 1e-6, "releasable SLMV resources (GABA)"),
    Var("gaba_E", "1", -1e-6, 1.0 + 1e-6, "effective SLMV resources (GABA)"),
    Var("glu", "mM", -1e-9, 1e3, "astrocytic (extra-synaptic) glutamate"),
    Var("gaba", "mM", -1e-9, 1e3, "astrocytic GABA"),
)


def release_rate(s, C, P):
    """f_a (1/ms): Heaviside threshold on astrocytic Ca times the three gate open fractions."""
    return torch.heaviside(C - P.c_thresh, 0.5 + 0.0 * C) * s.o1 * s.o2 * s.o3


def gliotransmission_drift(s, C, P):
    """``(a, b)`` of gates, SLMV pools and astrocytic transmitters at astrocytic Ca ``C`` (nM)."""
    f = release_rate(s, C, P)
    out = {}
    for j, (kp, km) in enumerate(((P.k1_plus, P.k1_minus), (P.k2_plus, P.k2_minus), (P.k3_plus, P.k3_minus)), 1):
        out[f"o{j}"] = (kp * C, kp * C + km)
    for tr in ("glu", "gaba"):
        R, E = getattr(s, f"{tr}_R"), getattr(s, f"{tr}_E")
        tau_rec, tau_inact = getattr(P, f"tau_rec_{tr}"), getattr(P, f"tau_inact_{tr}")
        out[f"{tr}_R"] = ((1.0 - E) / tau_rec, 1.0 / tau_rec + f)
        out[f"{tr}_E"] = (f * R, 1.0 / tau_inact + 0.0 * E)
        out[tr] = (getattr(P, f"n_{tr}") * getattr(P, f"g_v_{tr}") * E, getattr(P, f"g_c_{tr}") + 0.0 * E)
    return out
