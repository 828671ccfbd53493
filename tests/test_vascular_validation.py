"""dormanns2015 / dormanns2016 presets against the reruns of the authors' code
(../shared/reference/parameters/validation_targets.toml): resting and peak radius within 2 %, resting
SMC Ca, v_smc and perivascular K+ within 3 %."""

import tomllib

import numpy as np
import pytest
import torch

from ngvu_torch.cell.vascular import SUBMODELS, DormannsProtocol, Vascular
from ngvu_torch.params.loader import load_params

NO_OFF = {"nitric_oxide.V_maxNOS": 0.0, "nitric_oxide.K_dis": 0.0, "nitric_oxide.g_max": 0.0}
DT = 0.5  # s, slow step (the step bisects itself where its error estimate asks for it)
T_END = 600.0


@pytest.fixture(scope="module")
def runs():
    """Three members in one batch: Dormanns 2015, Dormanns 2016 with NO, Dormanns 2016 without NO.
    Records (t, radius, ca_smc, v_smc, k_perivascular, cgmp) every 5 s."""
    cases = [("dormanns2015", {}, DormannsProtocol(2015)), ("dormanns2016", {}, DormannsProtocol(2016)),
             ("dormanns2016", NO_OFF, DormannsProtocol(2016))]
    blocks = [Vascular(load_params(SUBMODELS, pre, ov), pre) for pre, ov, _ in cases]
    ps = [b.param_table() for b in blocks]
    y = torch.cat([b.init_state(p, [24.8]) for b, p in zip(blocks, ps)], dim=1)
    p = torch.cat(ps, dim=1)
    v = blocks[0]
    one = torch.zeros(1, dtype=torch.float64)
    rec = {}
    for k in range(int(round(T_END / DT))):
        t = k * DT
        win = [prot.window(t, DT, one) for _, _, prot in cases]
        u = {name: torch.cat([w.get(name, one) for w in win]) for name in ("k_input", "cotransport", "glu_cleft")}
        y = v.step(y, p, u, DT)
        t1 = round(t + DT, 6)
        if abs(t1 / 5.0 - round(t1 / 5.0)) < 1e-9:
            o = v.observables(y)
            rec[int(round(t1))] = np.stack([o[n].numpy() for n in
                                            ("radius", "ca_smc", "v_smc", "k_perivascular", "cgmp_smc")])
    assert bool((v.status(y) == 0).all())
    return rec


@pytest.fixture(scope="module")
def targets(shared_dir):
    with open(shared_dir / "reference/parameters/validation_targets.toml", "rb") as f:
        return tomllib.load(f)


def close(x, ref, rtol):
    assert abs(x / ref - 1.0) < rtol, (x, ref)


def test_dormanns2015_k_stimulus(runs, targets):
    t = targets["dormanns2015_nvu10"]
    r, ca, v, kp, _ = runs[200][:, 0]
    close(r, t["R_baseline_um"], 0.02)
    close(ca, t["Ca_i_baseline_uM"], 0.03)
    close(v, t["v_i_baseline_mV"], 0.03)
    close(kp, t["K_p_baseline_mM"], 0.03)
    peak = max(runs[k][0, 0] for k in runs if 200 < k <= 400)
    close(peak, t["R_peak_um"], 0.02)
    close(max(runs[k][3, 0] for k in runs if 200 < k <= 400), t["K_p_peak_mM"], 0.03)  # 5-s samples
    close(runs[300][3, 0], t["K_p_plateau_mM"], 0.03)
    for key, ref in t["R_samples_um"].items():
        if int(key[1:]) <= T_END:
            close(runs[int(key[1:])][0, 0], ref, 0.02)


def test_dormanns2016_no_on_and_off(runs, targets):
    t = targets["dormanns2016_no"]
    on, off = t["no_on_wss_on"], t["no_off"]
    close(runs[395][0, 1], on["R_baseline_um"], 0.02)
    close(max(runs[k][0, 1] for k in runs if k > 400), on["R_peak_um"], 0.02)
    close(runs[395][0, 2], off["R_baseline_um"], 0.02)
    close(max(runs[k][0, 2] for k in runs if k > 400), off["R_peak_um"], 0.02)
    base = t["baseline_no_on"]
    close(runs[395][1, 1], base["Ca_i_uM"], 0.03)
    close(runs[395][2, 1], base["v_i_mV"], 0.03)
    close(runs[395][4, 1], base["cGMP_uM"], 0.03)
    close(runs[395][0, 1] / runs[395][0, 2] - 1.0, t["resting_dilation_by_NO_percent"] / 100.0, 0.05)
    for key, ref in t["R_samples_no_on_um"].items():
        if int(key[1:]) <= T_END:
            close(runs[int(key[1:])][0, 1], ref, 0.02)
    for key, ref in t["R_samples_no_off_um"].items():
        if int(key[1:]) <= T_END:
            close(runs[int(key[1:])][0, 2], ref, 0.02)
