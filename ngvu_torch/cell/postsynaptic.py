"""Post-synaptic spine: AMPA, NMDA (Mg block), GABAa and GABAb receptor gates, currents and the PSP.

Units: ms, mV, mM, uS, MOhm, nA (the authors' raw numbers g = 3.5e-7 and R_in = 7.985e7 enter only
as the products R_in g; they are written here as uS and MOhm with the same products).

    dm_X/dt = alpha_X T_X (1 - m_X) - beta_X m_X          (T = cleft Glu for AMPA/NMDA, cleft GABA
                                                           for GABAa, cleft + astrocytic GABA for GABAb)
    I_X = g_X m_X (V - E_X),  I_NMDA = g_NMDA m_NMDA B(V) (V - E_NMDA)
    B(V) = 1/(1 + exp(-0.062 V) [Mg]/3.57)                 (Jahr & Stevens 1990)
    tau_mem dV/dt = -(V - V_rest) - R_in (I_AMPA + I_NMDA + I_GABAa + I_GABAb)
    EPSC = I_AMPA + I_NMDA, IPSC = I_GABAa + I_GABAb, PSP = V

``authors_coded`` (option value ``seed_coded``) reproduces the authors' code (docs/synapse.md):
I_NMDA uses the pre-synaptic Glu bouton voltage, I_GABAa and I_GABAb use the GABA bouton's Na gate m
instead of r_GABAa/r_GABAb, I_GABAb uses the Glu bouton voltage, and the Mg block is
1/(1 + exp(-0.062 V [Mg]/3.57)).
"""

from __future__ import annotations

import torch

from ..state import Var

STATES = (
    Var("m_ampa", "1", -1e-6, 1.0 + 1e-6, "AMPA open fraction"),
    Var("m_nmda", "1", -1e-6, 1.0 + 1e-6, "NMDA open fraction"),
    Var("r_gabaa", "1", -1e-6, 1.0 + 1e-6, "GABAa open fraction"),
    Var("r_gabab", "1", -1e-6, 1.0 + 1e-6, "GABAb open fraction"),
    Var("v", "mV", -200.0, 100.0, "spine membrane potential (PSP)"),
)

# Jahr & Stevens 1990 Mg block B(V) = 1/(1 + exp(-a V) [Mg]/K)
MG_BLOCK_SLOPE = 0.062  # 1/mV, a
MG_BLOCK_K = 3.57  # mM, K


def mg_block(v, mg, authors_coded: bool):
    """NMDA Mg block B(V) (``authors_coded``: [Mg]/K inside the exponent, as in the authors' code)."""
    if authors_coded:
        return 1.0 / (1.0 + torch.exp(-MG_BLOCK_SLOPE * v * mg / MG_BLOCK_K))
    return 1.0 / (1.0 + torch.exp(-MG_BLOCK_SLOPE * v) * mg / MG_BLOCK_K)


def currents(s, P, v_pre_glu, m_na_gaba, authors_coded: bool):
    """Receptor currents (nA) ``(I_AMPA, I_NMDA, I_GABAa, I_GABAb)`` at the step-start state."""
    v = s.v
    i_ampa = P.g_ampa * s.m_ampa * (v - P.e_ampa)
    if authors_coded:
        i_nmda = P.g_nmda * s.m_nmda * (v_pre_glu - P.e_nmda) * mg_block(v, P.mg, True)
        i_gabaa = P.g_gabaa * m_na_gaba * (v - P.e_gabaa)
        i_gabab = P.g_gabab * m_na_gaba * (v_pre_glu - P.e_gabab)
    else:
        i_nmda = P.g_nmda * s.m_nmda * mg_block(v, P.mg, False) * (v - P.e_nmda)
        i_gabaa = P.g_gabaa * s.r_gabaa * (v - P.e_gabaa)
        i_gabab = P.g_gabab * s.r_gabab * (v - P.e_gabab)
    return i_ampa, i_nmda, i_gabaa, i_gabab


def spine_drift(s, P, glu, gaba, gaba_astro, i_syn):
    """``(a, b)`` of the spine states; ``i_syn`` the four currents (frozen over the step)."""
    gate = lambda a, t, b: (a * t, a * t + b)  # noqa: E731  dm/dt = a T (1 - m) - b m
    i_tot = i_syn[0] + i_syn[1] + i_syn[2] + i_syn[3]
    return {
        "m_ampa": gate(P.alpha_ampa, glu, P.beta_ampa),
        "m_nmda": gate(P.alpha_nmda, glu, P.beta_nmda),
        "r_gabaa": gate(P.alpha_gabaa, gaba, P.beta_gabaa),
        "r_gabab": gate(P.alpha_gabab, gaba + gaba_astro, P.beta_gabab),
        "v": ((P.v_rest - P.r_in * i_tot) / P.tau_mem + 0.0 * s.v, 1.0 / P.tau_mem + 0.0 * s.v),
    }
