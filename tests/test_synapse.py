"""Quadripartite synapse: HH, release, cleft, astrocyte, noise, RNG invariance, float32, bad input.

References: an independent numpy HH + RK4, scipy Radau of an independent G-ChI implementation, the
authors' code numbers (../shared/reference/notes/ngvu_seed_model.md sections 3 and 9), the
Shuai-Jung noise variance law.
"""

import math

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from ngvu_torch.cell import astrocyte, release
from ngvu_torch.cell.synapse import N_STREAMS, SCHEMA, SUBMODELS, Synapse, _transmitter, options_for
from ngvu_torch.integrate import rng
from ngvu_torch.integrate.gates import exp_step, exp_step_rows
from ngvu_torch.integrate.torchdiffeq_adapter import odeint_rows
from ngvu_torch.params import load_params
from ngvu_torch.state import Rows

QUIET = {"stimulus.glu_amplitude": 0.0, "stimulus.gaba_amplitude": 0.0}


def trajectory(preset, n_steps, dt, overrides=None, batch=1, events=False, noise=False, dtype=torch.float64,
               record=("glu_v", "glu_c")):
    """Run the splitting step, recording rows every step. Returns ``{row: [n_steps, batch]}``."""
    ps = load_params(SUBMODELS, preset, overrides)
    syn = Synapse(ps, options_for(preset, events=events, noise=noise))
    p = syn.param_table(batch, dtype=dtype)
    y = syn.init_state(batch, dtype=dtype)
    keys = rng.stream_keys(0, torch.arange(batch), 1, N_STREAMS)
    lo, hi = SCHEMA.bounds(dtype)
    code = torch.zeros(batch, dtype=torch.int8)
    out = {r: torch.empty(n_steps, batch, dtype=dtype) for r in record}
    for i in range(n_steps):
        y, code, *_ = syn.step(y, p, torch.tensor(i * dt, dtype=torch.float64), torch.tensor(i), keys, dt,
                               code, lo, hi)
        for r in record:
            out[r][i] = y[SCHEMA.idx[r]]
    assert int(code.max()) == 0
    return out


# ---------------------------------------------------------------- independent HH reference (numpy)
def hh_reference(t_end, dt, amp=10.0, width=4.0):
    """Classic RK4 of the shifted HH membrane (Hermann et al. Sec. 3.2), independent of the engine."""
    def rates(v):
        an = 0.01 * (-v - 60) / (math.exp((-v - 60) / 10) - 1)
        am = 0.1 * (-v - 45) / (math.exp((-v - 45) / 10) - 1)
        return (an, 0.125 * math.exp((-v - 70) / 80), am, 4 * math.exp((-v - 70) / 18),
                0.07 * math.exp((-v - 70) / 20), 1 / (math.exp((-v - 40) / 10) + 1))

    def f(t, y):
        v, m, h, n = y
        an, bn, am, bm, ah, bh = rates(v)
        i_app = amp if 0.0 <= t <= width else 0.0
        dv = i_app - 120 * m**3 * h * (v - 45) - 36 * n**4 * (v + 82) - 0.3 * (v + 59.4)
        return np.array([dv, am * (1 - m) - bm * m, ah * (1 - h) - bh * h, an * (1 - n) - bn * n])

    an, bn, am, bm, ah, bh = rates(-70.0)
    y = np.array([-70.0, am / (am + bm), ah / (ah + bh), an / (an + bn)])
    ts, vs = [0.0], [y[0]]
    for i in range(int(round(t_end / dt))):
        t = i * dt
        k1 = f(t, y)
        k2 = f(t + dt / 2, y + dt / 2 * k1)
        k3 = f(t + dt / 2, y + dt / 2 * k2)
        k4 = f(t + dt, y + dt * k3)
        y = y + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        ts.append(t + dt)
        vs.append(y[0])
    return np.array(ts), np.array(vs)


def spike_times(t, v, thresh=0.0):
    """Upward crossings of ``thresh`` (linear interpolation)."""
    i = np.nonzero((v[:-1] < thresh) & (v[1:] >= thresh))[0]
    return t[i] + (thresh - v[i]) * (t[i + 1] - t[i]) / (v[i + 1] - v[i])


@pytest.fixture(scope="module")
def paper_spike():
    dt = 0.02
    tr = trajectory("paper", 1000, dt, {"stimulus.gaba_amplitude": 0.0})  # 20 ms, one 4-ms pulse at t = 0
    t = np.arange(1, 1001) * dt
    return t, tr["glu_v"][:, 0].numpy(), tr["glu_c"][:, 0].numpy()


def test_hh_rest_and_single_spike(paper_spike):
    t, v, _ = paper_spike
    quiet = trajectory("paper", 1000, 0.02, QUIET)["glu_v"][:, 0].numpy()
    assert abs(quiet[-1] + 70.0) < 0.5 and np.abs(quiet + 70.0).max() < 0.5
    spikes = spike_times(t, v)
    assert len(spikes) == 1
    assert 30.0 <= v.max() <= 45.0
    assert abs(v[-1] + 70.0) < 5.0  # back near rest after the after-hyperpolarisation


def test_hh_spike_time_converges_to_rk4_reference(paper_spike):
    t_ref, v_ref = hh_reference(12.0, 0.0005)
    t_spike_ref = spike_times(t_ref, v_ref)[0]
    t, v, _ = paper_spike
    t_spike = spike_times(np.concatenate([[0.0], t]), np.concatenate([[-70.0], v]))[0]
    assert abs(t_spike - t_spike_ref) < 0.05, (t_spike, t_spike_ref)
    assert abs(v.max() - v_ref.max()) < 2.0


def test_seed_bouton_calcium_after_spike():
    """Authors' code (Octave rerun, notes sec. 9.4): spike +36.9 mV, bouton Ca peak 5.70 uM at 15 ms. The run
    ends at 25 ms, past the accepted peak times (12-18 ms), with the Ca falling after its one peak (2500 eager
    steps of the seed synapse, ~50 s of a loaded CI core; 40 ms took 82 s)."""
    dt, n = 0.01, 2500
    tr = trajectory("seed", n, dt)
    t = np.arange(1, n + 1) * dt
    c = tr["glu_c"][:, 0].numpy() * 1e-3
    v = tr["glu_v"][:, 0].numpy()
    i = int(np.argmax(c))
    assert c[-1] < c[i]  # the peak lies inside the run
    assert abs(c[i] - 5.7) < 0.2 * 5.7, c[i]
    assert abs(t[i] - 15.0) < 0.2 * 15.0, t[i]
    assert 30.0 < v.max() < 45.0


# ------------------------------------------------------------------------------------- release
def _rest_calcium(preset):
    """Resting Glu-bouton Ca (nM) of the deterministic synapse, by dopri5 over 400 ms."""
    ps = load_params(SUBMODELS, preset, QUIET)
    syn = Synapse(ps, options_for(preset, events=False, noise=False))
    p = syn.param_table(1)
    y0 = syn.init_state(1)
    sol = odeint_rows(lambda t, y: syn.rhs(t, y, p), y0, torch.tensor([0.0, 400.0], dtype=torch.float64),
                      rtol=1e-8, atol=1e-10)
    return sol[-1], syn


def _spontaneous_rate(preset, dt, c_rest):
    """Spontaneous Glu release events per second at bouton Ca ``c_rest``: P(k >= 1) per step / dt."""
    ps = load_params(SUBMODELS, preset)
    syn = Synapse(ps, options_for(preset))
    R = _transmitter(Rows(syn.param_table(1), syn.pidx, "release."), "glu")
    mean = release.spontaneous_mean(torch.tensor([c_rest], dtype=torch.float64), R, dt, preset == "seed")
    return float(-torch.expm1(-mean)[0]) / (dt * 1e-3)


def test_poisson_sampler_matches_the_event_probability():
    """The counter-based inversion sampler reproduces P(k >= 1) and P(k = 2) of the Poisson law."""
    keys = rng.stream_keys(7, torch.arange(4000), 1, 1)[0]
    u = rng.uniform(keys[None, :], torch.arange(250)[:, None], torch.float64)  # 1e6 draws
    for mean in (1e-3, 0.3):
        k = rng.poisson_small(torch.full_like(u, mean), u)
        p1 = 1.0 - math.exp(-mean)
        p2 = mean**2 / 2 * math.exp(-mean)
        n = u.numel()
        assert abs(float((k >= 1).double().mean()) - p1) < 4 * math.sqrt(p1 / n)
        assert abs(float((k == 2).double().mean()) - p2) < 4 * math.sqrt(p2 / n) + 1e-6


def test_resting_state_and_spontaneous_rate_paper():
    y_rest, _ = _rest_calcium("paper")
    assert abs(float(y_rest[SCHEMA.idx["glu_v"], 0]) + 70.0) < 0.5
    c_rest = float(y_rest[SCHEMA.idx["glu_c"], 0])
    assert abs(c_rest - 110.6) < 3.0  # authors' resting bouton Ca (notes 2.1)
    r1 = _spontaneous_rate("paper", 0.02, c_rest)
    r2 = _spontaneous_rate("paper", 0.01, c_rest)
    assert 1.0 <= r1 <= 3.0 and 1.0 <= r2 <= 3.0
    assert abs(r1 - r2) / r2 < 0.05, (r1, r2)


def test_seed_spontaneous_rate_is_per_step():
    """Authors' code: 3.95 events/s at rest at dt = 0.01 ms; the per-step mean makes it dt dependent."""
    r = _spontaneous_rate("seed", 0.01, 110.6)
    assert abs(r - 3.95) < 0.05 * 3.95, r
    r_half = _spontaneous_rate("seed", 0.005, 110.6)
    assert abs(r_half / r - 2.0) < 0.01


def _cleft_after_event(preset, dt, steps_ms=20.0):
    ps = load_params(SUBMODELS, preset)
    syn = Synapse(ps, options_for(preset))
    R = _transmitter(Rows(syn.param_table(1), syn.pidx, "release."), "glu")
    s = {"R": torch.ones(1, dtype=torch.float64), "E": torch.zeros(1, dtype=torch.float64),
         "cleft": torch.zeros(1, dtype=torch.float64)}
    trace = []
    for i in range(int(round(steps_ms / dt))):
        f_r = torch.full((1,), float(R["f_single"]) if (preset == "seed" and i == 0) else 0.0, dtype=torch.float64)
        if preset == "paper" and i == 0:
            moved = R["u_vesicle"] * s["R"]
            s["R"], s["E"] = s["R"] - moved, s["E"] + moved
        d = release.recycling_drift(Rows(list(s.values()), {k: j for j, k in enumerate(s)}), R, f_r)
        s = {k: exp_step(v, *d[k], dt) for k, v in s.items()}
        trace.append(float(s["cleft"][0]))
    return np.array(trace), R


def test_one_glu_event_cleft_peak_and_clearance():
    trace, R = _cleft_after_event("seed", 0.01)
    assert abs(trace.max() - 0.15) < 0.015, trace.max()  # authors: 0.151-0.153 mM per event
    trace_p, _ = _cleft_after_event("paper", 0.02)
    assert abs(trace_p.max() - trace.max()) < 0.1 * trace.max()  # same quantum, dt-independent law
    # Washout with E = 0: the clearance time constant is 1/g_c = 0.33 ms (the "about 0.3 ms").
    g = torch.tensor([0.15], dtype=torch.float64)
    for _ in range(33):
        g = exp_step(g, torch.zeros(1, dtype=torch.float64), torch.tensor([float(R["g_c"])]), 0.01)
    assert abs(float(g[0]) / 0.15 - math.exp(-0.33 * 3.0)) < 1e-6


def test_stacked_eager_step_equals_the_row_by_row_step_bitwise():
    """:func:`exp_step_rows` steps the rows with drift terms as one stacked tensor when eager; it must give the
    bits of :func:`exp_step` row by row (the compiled layout), for a float and a per-column step, with the
    series branch of phi1 (b dt < 1e-4) and rows without terms left as they are."""
    g = torch.Generator().manual_seed(0)
    y = torch.rand(6, 64, generator=g, dtype=torch.float64)
    b = torch.rand(64, generator=g, dtype=torch.float64)
    terms = {"r0": (y[1] * 3.0, b), "r2": (y[0] - 1.0, b * 1e-7), "r3": (b, torch.zeros(64, dtype=torch.float64)),
             "r5": (y[4], torch.tensor(2.0, dtype=torch.float64))}
    names = [f"r{i}" for i in range(6)]
    for dt in (0.02, torch.rand(64, generator=g, dtype=torch.float64)):
        got = exp_step_rows(y, terms, names, dt)
        want = [exp_step(y[i], *terms[n], dt) if n in terms else y[i] for i, n in enumerate(names)]
        for n, a, w in zip(names, got, want):
            assert torch.equal(a, w), n


# ------------------------------------------------------------------------------------ astrocyte
def gchi_reference(t_end_ms, glu_mM, y0):
    """Independent numpy G-ChI (De Pitta 2009, paper constants) solved by Radau, rtol 1e-10."""
    c0, c1, v1, v2, v3, ker = 2000.0, 0.185, 0.006, 0.00011, 0.9, 100.0
    d1, d2, d3, d5, a2 = 130.0, 1049.0, 943.4, 82.34, 2e-7
    vb, kr, kp, kpi, nb = 0.5, 0.0013, 0.01, 600.0, 0.9
    vd, kd_, kpl, v3k, kD, k3, r5p = 0.05, 1500.0, 100.0, 2.0, 700.0, 1000.0, 5e-5

    def f(t, y):
        C, I, h = y
        cer = (c0 - C) / c1
        jchan = c1 * v1 * (I / (I + d1)) ** 3 * (C / (C + d5)) ** 3 * h**3 * (C - cer)
        jpump = v3 * C**2 / (C**2 + ker**2)
        jleak = c1 * v2 * (C - cer)
        keff = kr * (1 + kp / kr * C / (C + kpi))
        plcb = vb * glu_mM**nb / (glu_mM**nb + keff**nb)
        plcd = vd / (1 + I / kd_) * C**2 / (C**2 + kpl**2)
        deg = v3k * C**4 / (C**4 + kD**4) * I / (I + k3) + r5p * I
        alpha = a2 * d2 * (I + d1) / (I + d3)
        return [-jchan - jpump - jleak, plcb + plcd - deg, alpha * (1 - h) - a2 * C * h]

    t_eval = np.linspace(0, t_end_ms, 61)
    sol = solve_ivp(f, (0, t_end_ms), y0, method="Radau", rtol=1e-10, atol=1e-12, t_eval=t_eval)
    return sol.t, sol.y


def _astro_engine(dts, n_steps, glu_mM, y0, record_every):
    """The engine's astrocyte from ``y0``, one column per step of ``dts`` (ms, all columns in one batch: an eager
    step costs its dispatch, not its width), ``n_steps`` steps: ``[record, state, column]`` every
    ``record_every`` steps and at the start."""
    ps = load_params(SUBMODELS, "paper")
    syn = Synapse(ps, options_for("paper"))
    P = Rows(syn.param_table(1), syn.pidx, "astrocyte.")
    dt = torch.tensor(dts, dtype=torch.float64)
    y = torch.tensor(y0, dtype=torch.float64)[:, None].repeat(1, len(dts))
    glu = torch.full((len(dts),), glu_mM, dtype=torch.float64)
    idx = {"ca": 0, "ip3": 1, "h": 2}
    out = [y.clone()]
    for i in range(n_steps):
        d = astrocyte.astrocyte_drift(Rows(y, idx), P, glu, 0.0 * glu, abs_h=False)
        a = torch.stack([d[k][0] for k in idx])
        b = torch.stack([d[k][1] for k in idx])
        y = exp_step(y, a, b, dt)
        if (i + 1) % record_every == 0:
            out.append(y.clone())
    return torch.stack(out).numpy()


def test_astrocyte_matches_scipy_radau_over_30s():
    """The G-ChI astrocyte's exponential step against scipy Radau (rtol 1e-10) over 30 s (about three of its
    spontaneous oscillations): within 2e-3 at dt = 0.5 ms (25x the synapse step; 1e-3 at 0.25 ms, first
    order) and first-order convergence: doubling dt doubles the error. (dt = 0.5 and 1 ms as two columns of one
    batch, 60k eager steps of ~60 ops, ~1 min of one CI core; the 1-ms column runs on to 60 s, unused.)"""
    y0 = [100.0, 160.0, 0.5]
    t, ref = gchi_reference(30000.0, 0.002, y0)  # records every 0.5 s
    eng = _astro_engine([0.5, 1.0], 60000, 0.002, y0, 500)  # every 0.25 s (dt 0.5) and 0.5 s (dt 1)
    fine, coarse = eng[::2, :, 0].T, eng[: t.size, :, 1].T
    rel = np.abs(fine[:2] - ref[:2]) / np.abs(ref[:2])
    assert rel.max() < 2e-3, rel.max(axis=1)
    err2 = (np.abs(coarse[:2] - ref[:2]) / np.abs(ref[:2])).max()
    assert 1.6 < err2 / rel.max() < 2.4


def test_ip3r_noise_variance_scales_as_one_over_n():
    ps = load_params(SUBMODELS, "paper")
    syn = Synapse(ps, options_for("paper"))
    batch, dt, n_steps = 4000, 0.1, 400
    keys = rng.stream_keys(3, torch.arange(batch), 1, 2)
    idx = {"ca": 0, "ip3": 1, "h": 2}
    variances = {}
    for n_ip3r in (20.0, 80.0):
        P = Rows(syn.param_table(1).clone(), syn.pidx, "astrocyte.")
        P.t = list(P.t)
        P.t[syn.pidx["astrocyte.n_ip3r"]] = torch.tensor([n_ip3r], dtype=torch.float64)
        y = torch.tensor([100.0, 160.0, 0.5], dtype=torch.float64)[:, None].expand(3, batch).clone()
        y_det = y[:, :1].clone()
        zero = torch.zeros(batch, dtype=torch.float64)
        for i in range(n_steps):
            for state, noisy in ((y, True), (y_det, False)):
                s = Rows(state, idx)
                d = astrocyte.astrocyte_drift(s, P, zero[: state.shape[1]], zero[: state.shape[1]], abs_h=False)
                new = exp_step(state, torch.stack([d[k][0] for k in idx]), torch.stack([d[k][1] for k in idx]), dt)
                if noisy:
                    u = rng.uniform(keys, torch.tensor(i), torch.float64)
                    new[2] = new[2] + astrocyte.ip3r_noise(s, P, rng.box_muller(u[0], u[1]), dt, False)
                state.copy_(new)
        alpha, beta = astrocyte.gate_rates(Rows(y_det, idx), P)
        expected = float((alpha * (1 - y_det[2]) + beta * y_det[2])[0]) / n_ip3r * dt * n_steps
        variances[n_ip3r] = (float((y[2] - y_det[2, 0]).var()), expected)
    v20, e20 = variances[20.0]
    v80, e80 = variances[80.0]
    assert abs(v20 / e20 - 1.0) < 0.1 and abs(v80 / e80 - 1.0) < 0.1
    assert abs(v20 / v80 - 4.0) < 0.4


# ------------------------------------------------------------------- randomness and precision
def test_member_trajectory_is_bitwise_independent_of_batch_position():
    from ngvu_torch.cell.synapse import SynapseModel, VARIABLES
    from ngvu_torch.models import RunRequest

    ps = load_params(SUBMODELS, "paper", {"release.a3_glu": 1e4, "release.a3_gaba": 1e4})
    model = SynapseModel()
    rec = tuple(VARIABLES)
    big = model.run(ps, RunRequest(member_ids=torch.arange(1000), n_units=1, duration_s=0.004, record=rec,
                                   record_dt_ms=0.2, seed=11))
    alone = model.run(ps, RunRequest(member_ids=torch.tensor([537]), n_units=1, duration_s=0.004, record=rec,
                                     record_dt_ms=0.2, seed=11))
    assert float(big.variables["release_events_glu"].sum()) > 100  # the test exercises the random paths
    for name in rec:
        assert torch.equal(big.variables[name][537], alone.variables[name][0]), name
    other_seed = model.run(ps, RunRequest(member_ids=torch.tensor([537]), n_units=1, duration_s=0.004,
                                          record=rec, record_dt_ms=0.2, seed=12))
    assert not torch.equal(other_seed.variables["h_astro"], alone.variables["h_astro"])


def test_float32_close_to_float64_on_deterministic_parts():
    rows = ("glu_v", "glu_c", "glu_cer", "glu_ip3", "post_v", "astro_ca", "astro_ip3")
    r64 = trajectory("paper", 500, 0.02, record=rows)
    r32 = trajectory("paper", 500, 0.02, record=rows, dtype=torch.float32)
    for r in rows:
        a, b = r32[r].double(), r64[r]
        scale = b.abs().max()
        assert float((a - b).abs().max() / scale) < 1e-3, r


def test_stimulus_protocols_pulse_train_rate_and_bursts():
    from ngvu_torch.cell import stimulus

    t = torch.arange(0, 2000.0, 0.02, dtype=torch.float64)

    def onsets(overrides):
        ps = load_params(SUBMODELS, "paper", overrides)
        syn = Synapse(ps, options_for("paper"))
        i = stimulus.current(t, Rows(syn.param_table(1), syn.pidx, "stimulus."), "glu")
        on = (i > 0).to(torch.int8)
        return t[1:][(on[1:] - on[:-1]) == 1].tolist() + ([0.0] if bool(on[0]) else [])

    assert sorted(onsets({})) == [0.0]  # authors: one pulse every 10 s
    rate = onsets({"stimulus.glu_period": 50.0, "stimulus.glu_width": 1.0})  # regular spiking at 20 Hz
    assert len(rate) == 40
    burst = onsets({"stimulus.glu_period": 1000.0, "stimulus.glu_burst_n": 5.0, "stimulus.glu_burst_isi": 10.0,
                    "stimulus.glu_width": 2.0, "stimulus.glu_start": 100.0, "stimulus.glu_stop": 1500.0})
    assert sorted(round(x, 6) for x in burst) == [100.0, 110.0, 120.0, 130.0, 140.0,
                                                   1100.0, 1110.0, 1120.0, 1130.0, 1140.0]


def test_failing_member_is_frozen_with_a_status_code_and_others_go_on():
    from ngvu_torch.cell.synapse import SynapseModel
    from ngvu_torch.integrate import status
    from ngvu_torch.models import RunRequest

    ps = load_params(SUBMODELS, "paper")
    req = RunRequest(member_ids=torch.arange(3), n_units=2, duration_s=0.003, record=("v_pre_glu",),
                     record_dt_ms=0.1, per_member={"neuron.v3": torch.tensor([90.0, 1e4, 90.0]),  # saturated SERCA
                                                         "neuron.k3": torch.tensor([100.0, 1.0, 100.0])})
    r = SynapseModel().run(ps, req)
    assert r.status.tolist() == [status.OK, status.OUT_OF_RANGE, status.OK]
    v = r.variables["v_pre_glu"]
    assert bool(torch.isfinite(v).all())  # frozen at its last good state
    alone = SynapseModel().run(ps, RunRequest(member_ids=torch.tensor([2]), n_units=2, duration_s=0.003,
                                              record=("v_pre_glu",), record_dt_ms=0.1))
    assert torch.equal(alone.variables["v_pre_glu"][0], v[2])
