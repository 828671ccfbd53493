"""Order of accuracy of the MUSCL-Hancock scheme on one vessel: Boileau et al. 2015 common carotid.

Inputs from ../shared/reference/boileau2015 (openBF's CCA case: L 12.6 cm, R0 2.6485 mm, h0 0.24 mm,
E 700 kPa, gamma 2 (Poiseuille profile), rho 1.06 g/cm^3, RCR outlet, tabulated inflow). The model's
own Pries viscosity is kept (the case's 4 mPa s does not matter for the order). From the steady
state at the inflow of t = 0, the vessel is integrated to t = 0.15 s (waves cross it ~8 times,
with reflections at the Windkessel) at a fixed Courant number on 8, 16, 32 cells; the L1 error of
(A, Q) against a 256-cell solution, averaged onto the coarse cells, must fall at an observed order
>= 1.5.
"""

import csv
import math

import numpy as np
import torch

from ngvu_torch.arterial.inflow import TabulatedInflow
from ngvu_torch.arterial.network import load_network
from ngvu_torch.arterial.solver import ArterialModel
from ngvu_torch.params import load_params

T_END = 0.15


def _cca_network(shared_dir, tmp_path):
    table = shared_dir / "reference/boileau2015/cca_network_parameters.csv"
    row = next(csv.DictReader(table.read_text().splitlines()))
    path = tmp_path / "cca.csv"
    with open(path, "w") as f:
        f.write("vessel,name,length_cm,radius_cm,wall_thickness_cm,young_modulus_MPa,gamma,inlet_node,outlet_node,"
                "RT_boileau_Pa_s_m3,CT_boileau_m3_Pa\n")
        f.write(f"1,CCA,{float(row['L_m']) * 100},{float(row['R0_m']) * 100},{float(row['h0_m']) * 100},"
                f"{float(row['E_Pa']) * 1e-6},{row['gamma_profile']},0,1,"
                f"{float(row['R1_Pa_s_m3']) + float(row['R2_Pa_s_m3'])},{row['Cc_m3_Pa']}\n")
    return load_network(path, windkessel="boileau"), float(row["blood_rho_kg_m3"]) * 1e-3


def _solve(net, arterial, inflow, cells):
    m = ArterialModel(net, arterial, 1, cells_per_cm=cells / float(net.length[0]), inflow=inflow)
    s = m.initial_state("steady", q_in=inflow(torch.zeros(1, dtype=torch.float64)))
    n_steps = 96 * cells // 8  # Courant number ~0.7 on every grid
    dt = torch.full((1, 1), T_END / n_steps, dtype=torch.float64)
    for j in range(n_steps):
        s, _ = m.step(s, (j + 0.5) * dt[:, 0], dt)
    assert float(m.max_speed(s)[0] * dt[0, 0]) < 0.9
    return s.u[0][:, m.grid.real].numpy()  # [2, cells]


def test_order_of_accuracy_common_carotid(shared_dir, tmp_path):
    net, rho = _cca_network(shared_dir, tmp_path)
    arterial = load_params(["arterial"], overrides={"arterial.rho": rho}).values("arterial")
    inflow = TabulatedInflow.from_csv(shared_dir / "reference/boileau2015/cca_inlet_flow.csv")
    fine_n = 256
    fine = _solve(net, arterial, inflow, fine_n)
    errors = []
    grids = (8, 16, 32)
    for n in grids:
        coarse = _solve(net, arterial, inflow, n)
        ref = fine.reshape(2, n, fine_n // n).mean(axis=2)
        errors.append(np.abs(coarse - ref).mean(axis=1) / np.abs(ref).mean(axis=1))  # relative L1 of A, Q
    errors = np.array(errors)
    orders = np.log2(errors[:-1] / errors[1:])
    print("relative L1 errors (A, Q):", errors.tolist(), "observed orders:", orders.tolist())
    assert np.all(errors[-1] < errors[0])
    assert orders[-1].min() >= 1.5, orders
    assert math.isfinite(errors.sum())
