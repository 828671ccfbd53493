"""Unit conversions at the coupling interfaces (the only place where units change).

Each sub-model computes in the units of its literature (uM, mV, s for cells; cm, g, s for the
arterial network; SI for the capillary network). Values cross between them only through these
named factors and helpers.
"""

MMHG_TO_PA = 133.322387415  # 1 mmHg in Pa (conventional millimetre of mercury)
PA_TO_MMHG = 1.0 / MMHG_TO_PA
DYNCM2_TO_PA = 0.1  # 1 dyn/cm^2 = 0.1 Pa (arterial cgs pressure -> SI)
CM3_TO_M3 = 1e-6  # 1 cm^3 = 1e-6 m^3 (arterial flow -> capillary SI flow)
UM_TO_M = 1e-6
M_TO_UM = 1e6


def mmhg_to_pa(p):
    """Pressure in mmHg -> Pa."""
    return p * MMHG_TO_PA


def pa_to_mmhg(p):
    """Pressure in Pa -> mmHg."""
    return p * PA_TO_MMHG


def dyncm2_to_mmhg(p):
    """Pressure in dyn/cm^2 (Ba) -> mmHg."""
    return p * DYNCM2_TO_PA * PA_TO_MMHG


def mmhg_to_dyncm2(p):
    """Pressure in mmHg -> dyn/cm^2 (Ba)."""
    return p * MMHG_TO_PA / DYNCM2_TO_PA


def cm3s_to_m3s(q):
    """Volume flow in cm^3/s -> m^3/s."""
    return q * CM3_TO_M3


def m3s_to_cm3s(q):
    """Volume flow in m^3/s -> cm^3/s."""
    return q / CM3_TO_M3


# Arterial network (cgs) <-> SI lumped-parameter units.
PA_S_M3_TO_DYN_S_CM5 = 1e-5  # hydraulic resistance: 1 Pa s/m^3 = 1e-5 dyn s/cm^5
M3_PA_TO_CM5_DYN = 1e5  # compliance: 1 m^3/Pa = 1e5 cm^5/dyn
MPA_TO_DYNCM2 = 1e7  # Young's modulus: 1 MPa = 1e7 dyn/cm^2
MPAS_TO_POISE = 1e-2  # viscosity: 1 mPa s = 0.01 P (g/(cm s))
