"""Vascular block (ngvu_torch/cell/vascular.py): seed reproduction, paper calibration, an independent
scipy Radau solve, the multirate step and bad-input handling."""

import csv
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from ngvu_torch.cell.vascular import SCHEMA, SUBMODELS, Vascular
from ngvu_torch.errors import ConfigError
from ngvu_torch.integrate import status as st
from ngvu_torch.integrate.implicit import jacobian
from ngvu_torch.params.loader import load_params


def block(preset, **overrides):
    v = Vascular(load_params(SUBMODELS, preset, overrides), preset)
    return v, v.param_table()


def read_csv(path):
    rows = [r for r in csv.reader(Path(path).read_text().splitlines()) if r and not r[0].startswith("#")]
    return {h: np.array([float(r[i]) for r in rows[1:]]) for i, h in enumerate(rows[0])}


def t_(x):
    return torch.tensor([x], dtype=torch.float64)


# ---------------------------------------------------------------------------------------- seed
@pytest.fixture(scope="module")
def seed_windows(shared_dir):
    """Vessel-1 astrocytic Ca per 0.05-s window (end-of-window sample) and the authors' converged NVC replay."""
    d = read_csv(shared_dir / "reference/seed_ngvu_outputs/seed_ngvu_vessel1_subset_0p05s.csv")
    fine = read_csv(shared_dir / "reference/seed_ngvu_outputs/seed_ngvu_vessel1_astro_ca_10ms.csv")
    # the window inputs are the 10-ms trace sampled at each window end t_b (to 1e-4: in some windows
    # the seed's synapse takes 5001 steps, 0.01 ms more than its clock)
    ends = np.searchsorted(fine["t_ms"], np.round(d["t_s"] * 1000.0))
    np.testing.assert_allclose(fine["Ca_astro_nM_seed1"][ends], d["Ca_astro_nM_seed1"], rtol=1e-4)
    return d


def seed_run(seed_windows, substeps=1):
    v, p = block("seed")
    y = v.init_state(p, [4.5])
    radius = []
    for ca_nm in seed_windows["Ca_astro_nM_seed1"]:
        u = {"ca_astro": t_(ca_nm * 1e-3), "glu_cleft": t_(0.0)}
        for _ in range(substeps):
            y = v.step(y, p, u, 0.05 / substeps)
        radius.append(float(v.observables(y)["radius"][0]))
    return np.array(radius), v.status(y)


@pytest.fixture(scope="module")
def seed_radius(seed_windows):
    r, status = seed_run(seed_windows)
    assert int(status[0]) == st.OK
    return r


def test_seed_radius_collapse_follows_authors(seed_windows, seed_radius):
    """Seed preset driven by the authors' astrocytic Ca (50-ms windows, end-of-window sampling): the
    radius follows their converged replay 4.500 -> 2.832 (0.5 s) -> 2.152 (1 s) -> 1.788 (2 s) -> 1.758 um
    (2.5 s) within 0.5 %, and within 0.5 % at every window."""
    r = seed_radius
    t = seed_windows["t_s"]
    for when, ref in ((0.5, 2.832), (1.0, 2.152), (2.0, 1.788), (2.5, 1.758)):
        k = int(np.argmin(abs(t - when)))
        assert abs(r[k] / ref - 1.0) < 5e-3, (when, r[k], ref)
    assert np.max(abs(r / seed_windows["R_um_seed1"] - 1.0)) < 5e-3


def test_seed_multirate_halving_dt(seed_windows, seed_radius):
    """Halving the slow step (two 25-ms steps per 50-ms exchange window) changes R(t) by < 0.5 %."""
    r2, _ = seed_run(seed_windows, 2)
    assert np.max(abs(seed_radius / r2 - 1.0)) < 5e-3


def test_seed_nmda_pole_gives_status_not_crash():
    """The seed's wrong-signed NMDA current lowers neuronal Ca, below 0 for glutamate above ~7 uM; a caught
    glutamate sample (0.14 mM held for the 50-ms window) drives it through the pole of the nNOS activation
    (Ca_n ~ -0.371 uM, notes 4.3): that member ends with the status NO_POLE and goes on with Ca_n and nNOS
    held at their values before the crossing; its radius (which depends on them only through cGMP, on a
    100-s time scale) follows the healthy members'. A fatal code still freezes a member."""
    v, p = block("seed")
    assert -0.38 < v.ca_n_pole < -0.36
    y0 = v.init_state(p, torch.full((5,), 3.0, dtype=torch.float64))
    y, status = y0, torch.zeros(5, dtype=torch.int8)
    glu = torch.tensor([0.0, 1e-3, 0.025, 0.14, 50.0], dtype=torch.float64)  # mM
    ca = torch.full((5,), 0.06, dtype=torch.float64)
    inputs = {"ca_astro": ca, "glu_cleft": glu}
    for _ in range(4):
        y, status = v.advance(y, p, inputs, 0.05, status)
    assert status.tolist() == [st.OK, st.OK, st.OK, st.NO_POLE, st.NO_POLE]
    assert bool(torch.isfinite(y).all())
    ca_n, nnos = y[SCHEMA.idx["ca_n"]], y[SCHEMA.idx["nnos"]]
    assert 0.0 < float(ca_n[1]) < float(ca_n[0]) - 1e-3  # glutamate lowers neuronal Ca in the seed
    assert v.ca_n_pole < float(ca_n[2]) < 0.0  # negative, short of the pole: the member goes on
    assert bool((ca_n[3:] > v.ca_n_pole).all())  # held short of the pole
    radius = v.observables(y)["radius"]
    assert float(radius[0]) < 3.0  # every member kept moving ...
    assert float((radius[3:] / radius[0] - 1.0).abs().max()) < 1e-3  # ... the pole members alike
    y1, status1 = v.advance(y, p, inputs, 0.05, status)
    assert status1.tolist() == status.tolist()
    assert torch.equal(y1[SCHEMA.idx["ca_n"], 3:], ca_n[3:]) and torch.equal(y1[SCHEMA.idx["nnos"], 3:], nnos[3:])
    assert bool((y1[SCHEMA.idx["radius"], 3:] != radius[3:]).all())
    frozen = torch.tensor([st.OK, st.NONFINITE, st.OK, st.OK, st.OK], dtype=torch.int8)
    y2, status2 = v.advance(y0, p, {"ca_astro": ca, "glu_cleft": torch.zeros(5, dtype=torch.float64)}, 0.05, frozen)
    assert int(status2[1]) == st.NONFINITE and torch.equal(y2[:, 1], y0[:, 1])
    assert not torch.equal(y2[:, 0], y0[:, 0])


# ---------------------------------------------------------------------------------------- paper
def brain99_radius_classes(shared_dir):
    d = read_csv(shared_dir / "data/brain99/brain99_segments.csv")
    return sorted(set(d["radius_um"].tolist()))


def test_paper_rest_equals_segment_radius(shared_dir):
    """Paper preset: R0_pas is calibrated per unit so that the resting radius equals the segment radius
    (every brain99 radius class, 2-4.5 um) within 1 %, and stays there for 60 s; no state leaves its range."""
    radii = torch.tensor(brain99_radius_classes(shared_dir), dtype=torch.float64)
    assert radii.min() >= 2.0 and radii.max() <= 4.5 and radii.numel() >= 5
    v, p = block("paper")
    y = v.init_state(p, radii)
    status = torch.zeros(radii.numel(), dtype=torch.int8)
    for _ in range(120):
        y, status = v.advance(y, p, None, 0.5, status)
    assert bool((status == st.OK).all())
    np.testing.assert_allclose(v.observables(y)["radius"].numpy(), radii.numpy(), rtol=1e-2)
    # the calibrated wall is radius-specific: a tenfold smaller vessel than Dormanns' 20 um
    assert bool((y[SCHEMA.idx["r0_pas"]] < 5.0).all())


def test_paper_rest_is_found_once_per_distinct_unit(monkeypatch):
    """The rest is relaxed once per distinct unit (state, parameters, inputs) and copied to the units alike:
    six units of three kinds (radius and transmural pressure), three rests, bitwise each kind's rest alone."""
    v, p = block("paper")
    radii = torch.tensor([3.0, 2.5, 3.0, 3.0, 2.5, 3.0], dtype=torch.float64)
    p_tm = torch.tensor([4000.0, 4000.0, 4000.0, 3500.0, 4000.0, 4000.0], dtype=torch.float64)
    widths = []
    rest = Vascular._rest
    monkeypatch.setattr(Vascular, "_rest", lambda self, y, *a: widths.append(y.shape[1]) or rest(self, y, *a))
    y = v.init_state(p, radii, {"p_transmural": p_tm})
    assert widths == [3]
    for i in range(6):
        alone = v.init_state(p, radii[i:i + 1], {"p_transmural": p_tm[i:i + 1]})
        assert torch.equal(y[:, i], alone[:, 0]), i
    assert not torch.equal(y[:, 0], y[:, 3])


def test_substeps_gather_the_moving_columns_bitwise(monkeypatch):
    """ros2_adaptive gathers the columns still moving into a narrower batch once they fit a quarter of it: in a
    batch of 256 where 8 units get a Ca/glutamate step (many substeps) the later substeps run PAD (32) wide, and
    every column is bitwise the same column stepped in a batch of 32 (where nothing can be gathered)."""
    import ngvu_torch.integrate.implicit as imp
    from ngvu_torch.integrate.splitting import PAD

    v, p = block("paper")
    y = v.init_state(p, torch.full((256,), 3.0, dtype=torch.float64))
    ca = torch.full((256,), 0.1, dtype=torch.float64)
    ca[::32] = 0.6
    glu = (ca > 0.2).to(torch.float64) * 5.0
    widths = []
    step = imp.ros2_step
    monkeypatch.setattr(imp, "ros2_step", lambda f, z, h: widths.append(z.shape[1]) or step(f, z, h))
    wide = v.step(y, p, {"ca_astro": ca, "glu_cleft": glu}, 0.05)
    assert widths[0] == 256 and PAD in widths and widths.count(256) < len(widths) / 2
    for c in range(0, 256, PAD):
        part = v.step(y[:, c:c + PAD], p, {"ca_astro": ca[c:c + PAD], "glu_cleft": glu[c:c + PAD]}, 0.05)
        assert torch.equal(wide[:, c:c + PAD], part), c
    assert not torch.equal(wide[:, 0], wide[:, 1])


def test_first_substeps_carried_window_to_window(monkeypatch):
    """Each window's first trial substep is the previous window's first accepted one (FirstSubsteps): through
    windows of changing mean astrocytic Ca and glutamate (each starts a transient of SMC Ca) they take fewer
    substeps than with the whole window as first trial, every state agrees with that path within the step rule's
    tolerance (rtol 1e-3 of the local error; measured 6.5e-5 relative), and a column stepped alone with its own
    memory equals it in the batch, bitwise."""
    import ngvu_torch.integrate.implicit as imp
    from ngvu_torch.cell.vascular import FirstSubsteps

    v, p = block("paper")
    y0 = v.init_state(p, torch.linspace(2.5, 4.5, 8, dtype=torch.float64))
    calls = []
    step = imp.ros2_step
    monkeypatch.setattr(imp, "ros2_step", lambda f, z, h: calls.append(1) or step(f, z, h))

    def run(cols, memory):
        y, code, subs = y0[:, cols], torch.zeros(len(cols), dtype=torch.int8), FirstSubsteps() if memory else None
        for w in range(12):
            glu = torch.full((len(cols),), 1e-3 * ((7 * w) % 5), dtype=torch.float64)  # window means of 0-4 uM
            ca = torch.full((len(cols),), 0.1 + 0.1 * ((3 * w) % 4), dtype=torch.float64)  # 0.1-0.4 uM
            y, code = v.advance(y, p, {"ca_astro": ca, "glu_cleft": glu}, 0.05, code, subs)
        return y, code

    calls.clear()
    fresh, _ = run(list(range(8)), False)
    n_fresh = len(calls)
    calls.clear()
    carried, code = run(list(range(8)), True)
    n_carried = len(calls)
    assert (code == st.OK).all() and n_carried < 0.8 * n_fresh, (n_carried, n_fresh)  # measured 67 / 91
    assert torch.allclose(carried, fresh, rtol=1e-3, atol=1e-6)
    alone, _ = run([5], True)
    assert torch.equal(alone[:, 0], carried[:, 5])


def test_paper_bursts_dilate_and_recover():
    """Paper preset, 300 s with a 10-s astrocytic Ca/glutamate burst every 120 s (0.1 -> 0.2 uM, 10 uM):
    every burst dilates the vessel (> 2 %), the radius returns to the segment radius within 1 % before
    the next one, and no state leaves its physical range."""
    v, p = block("paper")
    radii = torch.tensor([2.0, 4.5], dtype=torch.float64)
    y = v.init_state(p, radii)
    status = torch.zeros(2, dtype=torch.int8)
    peak = radii.clone()
    for k in range(300):
        t = 1.0 * k
        on = (t % 120.0) < 10.0
        u = {"ca_astro": torch.full((2,), 0.2 if on else 0.1, dtype=torch.float64),
             "glu_cleft": torch.full((2,), 0.01 if on else 0.0, dtype=torch.float64)}
        y, status = v.advance(y, p, u, 1.0, status)
        r = v.observables(y)["radius"]
        peak = torch.maximum(peak, r)
        if t + 1.0 in (120.0, 240.0):  # end of a cycle
            np.testing.assert_allclose(r.numpy(), radii.numpy(), rtol=1e-2)
    assert bool((status == st.OK).all())
    assert bool((peak > 1.02 * radii).all())


def test_paper_against_scipy_radau():
    """Frozen synaptic inputs (astrocytic Ca 0.2 uM, cleft glutamate 1 mM) from the paper resting state:
    the slow steps (100 ms) agree with an independent scipy Radau solve (rtol 1e-9) of the same
    right-hand side within 0.5 % on the radius over 100 s."""
    v, p = block("paper")
    y0 = v.init_state(p, [3.0])
    u = {"ca_astro": t_(0.2), "glu_cleft": t_(1.0)}
    times = np.arange(0.0, 100.0 + 1e-9, 5.0)

    def f(_, x):
        return v.rhs(torch.from_numpy(x)[:, None], p, u)[:, 0].numpy()

    def jac(_, x):
        return jacobian(lambda z: v.rhs(z, p, u), torch.from_numpy(x)[:, None])[1][0].numpy()

    ref = solve_ivp(f, (0.0, 100.0), y0[:, 0].numpy(), method="Radau", rtol=1e-9, atol=1e-12 * np.maximum(
        abs(y0[:, 0].numpy()), 1.0), jac=jac, t_eval=times)
    assert ref.success
    r_ref = ref.y[SCHEMA.idx["radius"]]
    assert np.ptp(r_ref) > 0.03 * r_ref[0]  # the inputs move the radius: a real test
    y, r = y0, [float(y0[SCHEMA.idx["radius"], 0])]
    for k in range(1, 1001):
        y = v.step(y, p, u, 0.1)
        if k % 50 == 0:
            r.append(float(y[SCHEMA.idx["radius"], 0]))
    assert np.max(abs(np.array(r) / r_ref - 1.0)) < 5e-3


def test_neuronal_ca_exact_windows_against_radau(monkeypatch):
    """Neuronal Ca is linear with the glutamate held (nitric_oxide.ca_n_drive), so every substep takes it exactly
    (nitric_oxide.ca_n_exact) and its 13-ms relaxation no longer sets the substeps. Through 20 windows of changing
    mean glutamate (0-4 uM, as a stochastic synapse gives) and astrocytic Ca (0.1-0.4 uM), from the paper rest,
    every state agrees with an independent scipy Radau solve (rtol 1e-9, the inputs held per window) within a few
    times the step rule's tolerance (measured: Ca_n 9e-12, the worst state, w_smc, 1.5e-3 relative to |x| + floor,
    in 7.2 substeps per window; with Ca_n in the ROS2 error control: 3e-4, 7.1e-4 and 11.0)."""
    import ngvu_torch.integrate.implicit as imp

    v, p = block("paper")
    y0 = v.init_state(p, [3.0])
    calls = []
    step = imp.ros2_step
    monkeypatch.setattr(imp, "ros2_step", lambda f, z, h: calls.append(1) or step(f, z, h))
    floor = v.floor[:, 0].numpy()
    x, y, worst = y0[:, 0].numpy(), y0, np.zeros(len(SCHEMA))
    for w in range(20):
        u = {"ca_astro": t_(0.1 + 0.1 * ((3 * w) % 4)), "glu_cleft": t_(1e-3 * ((7 * w) % 5))}
        f = lambda _, z: v.rhs(torch.from_numpy(z)[:, None], p, u)[:, 0].numpy()  # noqa: E731
        jac = lambda _, z: jacobian(lambda q: v.rhs(q, p, u), torch.from_numpy(z)[:, None])[1][0].numpy()  # noqa: E731
        ref = solve_ivp(f, (0.0, 0.05), x, method="Radau", rtol=1e-9, atol=1e-13 * (abs(x) + floor), jac=jac)
        assert ref.success
        x = ref.y[:, -1]
        y, code = v.advance(y, p, u, 0.05, torch.zeros(1, dtype=torch.int8))
        assert int(code[0]) == st.OK
        worst = np.maximum(worst, abs(y[:, 0].numpy() - x) / (abs(x) + floor))
    assert worst[SCHEMA.idx["ca_n"]] < 1e-9
    assert worst.max() < 5e-3
    assert len(calls) < 8 * 20


def test_paper_multirate_halving_dt():
    """Paper preset under a stimulus that triggers an SMC Ca spike (CICR) after ~12 s: halving the slow
    step (100 -> 50 ms) changes R(t) by < 0.5 % (the step bisects itself through the spike)."""
    v, p = block("paper")
    y0 = v.init_state(p, [2.5])
    u = {"ca_astro": t_(0.3), "glu_cleft": t_(0.2)}
    out = []
    for n in (1, 2):
        y, r = y0, []
        for _ in range(160):
            for _ in range(n):
                y = v.step(y, p, u, 0.1 / n)
            r.append(float(y[SCHEMA.idx["radius"], 0]))
        out.append(np.array(r))
    assert np.ptp(out[1]) > 0.01 * out[1][0]
    assert np.max(abs(out[0] / out[1] - 1.0)) < 5e-3


def test_paper_sr_uptake_is_limited_by_smc_ca():
    """Paper SR uptake driven by the astrocytic Ca (arXiv:2504.02540 Sec. 3.4): equal to the text's
    B c^2/(c_b^2 + c^2) while the astrocytic Ca is at or below the SMC Ca, first order in the SMC Ca
    (-> 0 as Ca_i -> 0) above it; a held astrocytic Ca of 0.8 uM keeps every state in range over 30 s
    (with the text's flux alone the same run drives SMC Ca out of its range)."""
    from ngvu_torch.cell import smc_ec

    v, p = block("paper")
    y = v.init_state(p, [3.0]).repeat(1, 5)
    q = v._q(p)
    ca = torch.tensor([1e-6, 0.05, 0.2, 0.5, 1.0], dtype=torch.float64)
    ca_astro = torch.full((5,), 0.5, dtype=torch.float64)
    s = {n: y[SCHEMA.idx[n]] for n in SCHEMA.names} | {"ca_smc": ca, "s_smc": torch.zeros(5, dtype=torch.float64)}
    d, _ = smc_ec.rates(s, q, s["k_p"], torch.full((5,), 30.0, dtype=torch.float64), ca_astro,
                        torch.zeros(5, dtype=torch.float64))
    j_up = d["s_smc"]  # empty SR: no CICR, no leak
    b, c_b = float(q["B_i"].reshape(-1)[0]), float(q["c_b_i"].reshape(-1)[0])
    text = b * 0.5**2 / (c_b**2 + 0.5**2)
    np.testing.assert_allclose(j_up.numpy(), text * np.minimum(1.0, ca.numpy() / 0.5), rtol=1e-12)
    assert float(j_up[0]) < 1e-5 * text

    radii = torch.tensor([2.0, 4.5], dtype=torch.float64)
    y = v.init_state(p, radii)
    status = torch.zeros(2, dtype=torch.int8)
    u = {"ca_astro": torch.full((2,), 0.8, dtype=torch.float64), "glu_cleft": torch.zeros(2, dtype=torch.float64)}
    low = math.inf
    for _ in range(30):
        y, status = v.advance(y, p, u, 1.0, status)
        low = min(low, float(y[SCHEMA.idx["ca_smc"]].min()))
    assert bool((status == st.OK).all()) and low > 0.05


# ---------------------------------------------------------------------------------------- checks
def test_observables_units_and_conservation():
    v, p = block("dormanns2016")
    y = v.init_state(p, [24.8])
    for _ in range(20):
        y = v.step(y, p, None, 0.1)
    o = v.observables(y)
    assert set(o) == {"radius", "ca_smc", "ca_ec", "ip3_smc", "ip3_ec", "v_smc", "v_ec", "no_smc", "cgmp_smc",
                      "f_r", "k_perivascular"}
    s = SCHEMA.as_dict(y)
    assert 0.0 <= float(s["mp"] + s["amp"] + s["am"]) <= 1.0  # M = 1 - Mp - AMp - AM >= 0
    assert 0.0 <= float(s["e_b"] + s["e_6c"]) <= 1.0
    assert 1.0 < float(o["k_perivascular"]) < 20.0  # mM, not uM
    assert SCHEMA.vars[SCHEMA.idx["radius"]].units == "um"


@pytest.mark.parametrize("bad", [0.0, -2.0, math.nan, math.inf])
def test_bad_radius(bad):
    v, p = block("paper")
    with pytest.raises(ConfigError, match="radius"):
        v.init_state(p, [3.0, bad])


@pytest.mark.parametrize("overrides, match", [
    ({"wall.constant_area": 0.5}, "switch"),
    ({"nitric_oxide.nmda_sign": 0.0}, "nmda_sign"),
    ({"wall.E_act": 1000.0}, "E_act"),
    ({"crossbridge.F_r_max": 0.5}, "F_r_max"),
    ({"nitric_oxide.r_l_fixed": 0.0, "nitric_oxide.lumen_radius_scale": 0.0}, "r_l"),
])
def test_inconsistent_parameters(overrides, match):
    with pytest.raises(ConfigError, match=match):
        block("paper", **overrides)


def test_bad_preset_and_inputs():
    with pytest.raises(ConfigError, match="preset"):
        Vascular(load_params(SUBMODELS, "seed"), "paper")
    with pytest.raises(ConfigError, match="preset"):
        Vascular(load_params(SUBMODELS, "paper"), "nvu12")
    v, p = block("paper")
    y = v.init_state(p, [3.0])
    with pytest.raises(ConfigError, match="unknown vascular input"):
        v.rhs(y, p, {"glutamate": t_(1.0)})
    with pytest.raises(ConfigError, match="glu_cleft has 3 values"):
        v.step(y, p, {"glu_cleft": torch.zeros(3, dtype=torch.float64)}, 0.05)
    with pytest.raises(ConfigError, match="dt_s"):
        v.step(y, p, None, 0.0)
    va, pa = block("paper", **{"wall.constant_area": 1.0})
    with pytest.raises(ConfigError, match="constant_area"):
        va.init_state(pa, [3.0])


def test_paper_oscillating_rest_cannot_be_calibrated():
    """With the SR uptake on SMC Ca (Dormanns), J_PLC = 0.4 uM/s gives Koenigsberger vasomotion: the rest is
    unstable (an L-stable march would still settle on it), so no resting radius can be calibrated."""
    v, p = block("paper", **{"smc_ec.J_PLC": 0.4, "smc_ec.uptake_astro": 0.0})
    with pytest.raises(ConfigError, match="J_PLC"):
        v.init_state(p, [3.0])
