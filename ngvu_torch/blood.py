"""Blood rheology shared by the arterial and the capillary models.

Pries in-vivo apparent viscosity (Pries et al. 1994, Circ Res 75:904; restated in Pries et al. 1996,
Cardiovasc Res 32:654, Eqs. 5, 7, 8), with D the vessel diameter in um and H_D the discharge
haematocrit:

    mu_rel = [1 + (mu_045 - 1) ((1-H)^C - 1)/((1-0.45)^C - 1) f] f,   f = (D/(D-1.1))^2
    mu_045 = 6 exp(-0.085 D) + 3.2 - 2.44 exp(-0.06 D^0.645)
    C      = (0.8 + exp(-0.075 D)) (-1 + 1/(1 + 1e-11 D^12)) + 1/(1 + 1e-11 D^12)
    mu     = mu_plasma mu_rel

Works on floats, numpy arrays and torch tensors alike.
"""

MU_PLASMA = 1.0e-3  # Pa s, plasma viscosity (Koppl et al. code)
HAEMATOCRIT = 0.45  # discharge haematocrit of the paper


def _exp(x):
    try:
        return x.exp()
    except AttributeError:
        import numpy as np

        return np.exp(x)


def pries_relative_viscosity(d_um, hd=HAEMATOCRIT):
    """Relative apparent viscosity (-) for diameter ``d_um`` (um) and discharge haematocrit ``hd``."""
    f = (d_um / (d_um - 1.1)) ** 2
    mu45 = 6.0 * _exp(-0.085 * d_um) + 3.2 - 2.44 * _exp(-0.06 * d_um**0.645)
    s = 1.0 / (1.0 + 1e-11 * d_um**12)
    c = (0.8 + _exp(-0.075 * d_um)) * (s - 1.0) + s
    shape = ((1.0 - hd) ** c - 1.0) / ((1.0 - 0.45) ** c - 1.0)
    return (1.0 + (mu45 - 1.0) * shape * f) * f


def pries_viscosity(d_um, hd=HAEMATOCRIT, mu_plasma=MU_PLASMA):
    """Apparent blood viscosity (Pa s) for diameter ``d_um`` (um)."""
    return mu_plasma * pries_relative_viscosity(d_um, hd)
