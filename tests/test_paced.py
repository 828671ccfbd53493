"""Event-paced stepping of the ``paper`` synapse (issue 15): the stochastic laws at any step, the stimulus
edges, agreement with the fixed 0.02-ms step on the deterministic parts, and bitwise member invariance.

References: scipy's matrix exponential of the sensor chain, the Poisson law 1 - exp(-lambda dt), a
brute-force scan of the stimulus current, and the fixed-step run of the same model.
"""

import json
import os
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import scipy.linalg
import torch

from ngvu_torch import ConfigError, simulate
from ngvu_torch.cell import release, stimulus
from ngvu_torch.cell.synapse import _transmitter, options_for
from ngvu_torch.integrate import rng
from ngvu_torch.params import load_params

N = 200_000  # samples of the law tests: 3 sigma of a probability p is 3 sqrt(p (1 - p) / N) < 0.0034


def _release_params():
    ps = load_params(("release",), "paper")
    return {k: torch.tensor([v], dtype=torch.float64) if isinstance(v, float) else v
            for k, v in _transmitter(SimpleNamespace(**{k.split(".", 1)[1]: ps[k].value for k in ps}), "glu").items()}


def _uniforms(n, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, generator=g, dtype=torch.float64)


@pytest.mark.parametrize("c_nM, horizon_ms, fuses", [(100.0, 3.0, False), (5000.0, 0.5, False),
                                                     (20000.0, 0.2, False), (20000.0, 0.3, True)])
def test_sensor_paths_give_the_exact_chain_law(c_nM, horizon_ms, fuses):
    """Paced sensor steps (a four-transition path per step, the step ending by its horizon or earlier at an
    arbitrary limit, as the step rule cuts steps) from state 1 to a horizon: the end states have the law of
    row 1 of scipy's expm(Q T) of the 7-state chain. Refractory case: state 7 returns at rate delta; fusing
    case (``fuses``): a sensor that reaches 7 fuses there (7 absorbing, delta = 0 in Q), so the fraction in 7 is
    the first-passage probability by T."""
    R = _release_params()
    kon, koff, gamma, delta = (float(R[n]) for n in ("kon", "koff", "gamma", "delta"))
    Q = np.zeros((7, 7))
    for i in range(7):
        x = i + 1
        fwd = (6 - x) * kon * c_nM if x <= 5 else (gamma if x == 6 else 0.0)
        bwd = (0.0 if fuses else delta) if x == 7 else (x - 1) * koff
        if i < 6:
            Q[i, i + 1] = fwd
        if i > 0:
            Q[i, i - 1] = bwd
        Q[i, i] = -(fwd + bwd)
    exact = scipy.linalg.expm(Q * horizon_ms)[0]
    c = torch.full((N,), c_nM, dtype=torch.float64)
    x = torch.ones(N, dtype=torch.float64)
    t = torch.zeros(N, dtype=torch.float64)
    g = torch.Generator().manual_seed(1)
    for _ in range(10_000):
        if not bool(((t < horizon_ms) & ~((x == 7.0) & fuses)).any()):
            break
        draws = [tuple(torch.rand(N, generator=g, dtype=torch.float64) for _ in range(2)) for _ in range(4)]
        states, times, known = release.sensor_path(x, c, draws, R)
        limit = torch.rand(N, generator=g, dtype=torch.float64) * horizon_ms / 3  # other reasons to end a step
        dt = torch.minimum(torch.minimum(known, limit), horizon_ms - t).clamp(min=0.0)
        x = torch.where(x == 7.0, 7.0, release.sensor_at(states, times, dt)) if fuses else release.sensor_at(
            states, times, dt)
        t = t + dt
    freq = torch.bincount(x.long(), minlength=8)[1:].double().numpy() / N
    sigma = np.sqrt(exact * (1 - exact) / N)
    assert np.all(np.abs(freq - exact) <= 4 * sigma + 1e-12), (freq, exact)


def test_spontaneous_release_keeps_its_law_at_a_paced_step():
    """At rest and a 1-ms step (the longest paced step), the release probability per step is 1 - exp(-lambda dt)
    with lambda(c) = a3 / (1 + exp((a1 - c)/a2)) (the sensors stay unbound: they move only with their clocks)."""
    R = _release_params()
    c = torch.full((N,), 100.0, dtype=torch.float64)
    dt = torch.full((N,), 1.0, dtype=torch.float64)
    one = torch.ones(N, dtype=torch.float64)
    s = SimpleNamespace(x1=one, x2=one, t_since=torch.full((N,), 1e6, dtype=torch.float64))
    u = rng.uniform(rng.stream_keys(0, torch.arange(N), 1, 3), torch.tensor(7), torch.float64)
    *_, n = release.release_events(s, c, c * 0 - 70.0, dt, u[0], u[1], u[2], R, False, -59.94, sensors=(one, one))
    lam = float(R["a3"] / (1 + torch.exp((R["a1"] - 100.0) / R["a2"])))
    p = 1 - np.exp(-lam * 1.0)
    assert abs(float((n > 0).double().mean()) - p) <= 4 * np.sqrt(p * (1 - p) / N)


def test_next_edge_is_the_next_switch_of_the_stimulus():
    """Against a 0.01-ms scan of the current, for a burst protocol with a stop."""
    T = lambda v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
    S = SimpleNamespace(glu_start=T(3.3), glu_period=T(50.0), glu_burst_isi=T(7.0), glu_burst_n=T(3.0),
                        glu_width=T(2.0), glu_stop=T(400.0), glu_amplitude=T(10.0))
    ts = torch.arange(0.0, 500.0, 0.01, dtype=torch.float64)
    cur = stimulus.current(ts, S, "glu")
    switches = ts[1:][cur[1:] != cur[:-1]].numpy()
    for t0 in np.random.default_rng(0).uniform(0.0, 480.0, 400):
        if np.abs(switches - t0).min() < 0.011:  # within the scan's resolution of a switch
            continue
        later = switches[switches > t0 + 1e-9]
        expected = later[0] if later.size else np.inf
        got = float(stimulus.next_edge(T([t0]), S, "glu")[0])
        assert got == expected or abs(got - expected) <= 0.011, (t0, got, expected)


def test_paced_is_refused_for_the_authors_release_law():
    with pytest.raises(ConfigError, match="stepping = 'paced'"):
        options_for("seed", stepping="paced")
    assert options_for("paper").stepping == "paced" and options_for("seed").stepping == "fixed"


RECORD = ["v_pre_glu", "ca_bouton_glu", "ca_er_glu", "ca_astro", "h_astro", "psp"]


@pytest.fixture(scope="module")
def deterministic_runs():
    """Paper synapse, no events and no noise, 30 ms from the stimulus pulse at t = 0: fixed, and paced at the
    default tolerance and at half of it."""
    run = lambda stepping, **o: simulate(  # noqa: E731
        "synapse", preset="paper", n_units=1, duration_s=0.03, compile=False, record=RECORD, record_dt_ms=0.1,
        options={"noise": False, "events": False, "stepping": stepping, **o})
    tol = options_for("paper").pace_tol
    return run("fixed"), run("paced"), run("paced", pace_tol=tol / 2)


def _err(a, b, name):
    """Max |a - b| of a variable relative to the peak of ``b``."""
    return float(np.abs(a[name].values - b[name].values).max() / np.abs(b[name].values).max())


def test_paced_agrees_with_the_fixed_step_on_the_deterministic_parts(deterministic_runs):
    """Through the spike and its Ca transient: astrocytic Ca and the IP3R gate within 0.5 % of the fixed step
    (the vascular block's inputs), bouton and ER Ca within 1 % of their peak, the membrane within 2.5 mV
    (the spike's timing within a fraction of a step); halving the tolerance brings the bouton Ca closer."""
    fixed, paced, half = deterministic_runs
    assert fixed.v_pre_glu.values.max() > 0.0  # the pulse makes a spike
    for name in ("ca_astro", "h_astro"):
        assert _err(paced, fixed, name) <= 5e-3, name
    for name in ("ca_bouton_glu", "ca_er_glu"):
        assert _err(paced, fixed, name) <= 1e-2, name
    assert np.abs(paced.v_pre_glu.values - fixed.v_pre_glu.values).max() < 2.5
    assert _err(half, fixed, "ca_bouton_glu") < _err(paced, fixed, "ca_bouton_glu")


def test_paced_member_is_bitwise_independent_of_its_batch():
    """Member 3 alone, and among 130 members (a wider batch that narrows as its columns finish at different
    times), with events and noise: the same bits."""
    kw = dict(preset="paper", n_units=1, duration_s=0.004, compile=False, record=["v_pre_glu", "glu_cleft",
              "h_astro", "release_events_glu"], record_dt_ms=1.0,
              overrides={"release.a3_glu": 4000.0})  # frequent spontaneous releases: columns differ in pace
    alone = simulate("synapse", members=[3], **kw)
    among = simulate("synapse", members=130, **kw).sel(member=[3])
    assert float(among.release_events_glu.sum()) >= 0
    for n in alone.data_vars:
        np.testing.assert_array_equal(alone[n].values, among[n].values, err_msg=n)


LONG = os.environ.get("NGVU_LONG") == "1"
STAT_MEMBERS, STAT_DURATION_S, STAT_FROM_S = 64, 20.0, 10.0


def unit_statistics(stepping: str, **options) -> dict[str, np.ndarray]:
    """Per member (64 single-unit members of the paper unit over 20 s, compiled): release rates (1/s over the
    run), astrocytic Ca oscillation (mean, period from the upward crossings of its mean, 5-95 % amplitude) and
    radius (mean, SD, 5 and 95 %) over 10-20 s."""
    ds = simulate("unit", preset="paper", members=STAT_MEMBERS, n_units=1, duration_s=STAT_DURATION_S, seed=11,
                  compile=True, record=["radius", "ca_astro", "release_events_glu", "release_events_gaba"],
                  options={"stepping": stepping, **options})
    late = ds.sel(time=slice(STAT_FROM_S, None)).isel(unit=0)
    ca, r = late.ca_astro.values, late.radius.values
    above = ca > ca.mean(axis=1, keepdims=True)
    crossings = (above[:, 1:] & ~above[:, :-1]).sum(axis=1)
    span = STAT_DURATION_S - STAT_FROM_S
    return {
        "release_glu_per_s": ds.release_events_glu.isel(unit=0).sum("time").values / STAT_DURATION_S,
        "release_gaba_per_s": ds.release_events_gaba.isel(unit=0).sum("time").values / STAT_DURATION_S,
        "ca_mean_uM": ca.mean(axis=1), "ca_period_s": span / np.maximum(crossings, 1),
        "ca_amplitude_uM": np.percentile(ca, 95, axis=1) - np.percentile(ca, 5, axis=1),
        "radius_mean_um": r.mean(axis=1), "radius_sd_um": r.std(axis=1),
        "radius_p5_um": np.percentile(r, 5, axis=1), "radius_p95_um": np.percentile(r, 95, axis=1),
    }


def compare(a: dict, b: dict) -> dict[str, dict]:
    """Per statistic: the two ensemble means, the standard error of their difference and z = diff / se."""
    out = {}
    for k in a:
        se = float(np.sqrt(a[k].var(ddof=1) / a[k].size + b[k].var(ddof=1) / b[k].size))
        diff = float(a[k].mean() - b[k].mean())
        out[k] = {"a": float(a[k].mean()), "b": float(b[k].mean()), "se": se,
                  "z": diff / se if se > 0 else (0.0 if diff == 0 else np.inf)}
    return out


@pytest.mark.skipif(not LONG, reason="three compiled runs of 64 units x 20 s (about 15 min with cold compiles on the "
                    "2-core CPU); run with NGVU_LONG=1 -k statistics")
def test_paced_statistics_agree_with_the_fixed_step_within_their_sampling_error():
    """Paced against fixed, and paced at half the tolerance against paced: every statistic's ensemble mean within
    4 standard errors of the difference (64 members each; power: a shift of 4 SE is detected, which is stated per
    statistic in the kept JSON as 4 se / mean). NGVU_KEEP=FILE.json keeps the numbers."""
    tol = options_for("paper").pace_tol
    fixed, paced, half = unit_statistics("fixed"), unit_statistics("paced"), unit_statistics("paced", pace_tol=tol / 2)
    result = {"paced_vs_fixed": compare(paced, fixed), "half_tol_vs_paced": compare(half, paced)}
    if os.environ.get("NGVU_KEEP"):
        Path(os.environ["NGVU_KEEP"]).write_text(json.dumps(result, indent=1))
    for case, stats in result.items():
        for name, s in stats.items():
            assert abs(s["z"]) <= 4.0, (case, name, s)


# The spike-train experiment: pair i is member i without and with a 20-Hz Glu train over 1-3 s (ms below), the
# same random streams; GABA off. The response window for the astrocytic Ca event and the vessel's gain.
TRAIN = {"stimulus.glu_start": (1e9, 1000.0), "stimulus.glu_period": (1e4, 50.0), "stimulus.glu_stop": (1e12, 3000.0)}
TRAIN_FROM_S, TRAIN_TO_S = 1.0, 3.0
CA_EVENT_BY_S, GAIN_PEAK_BY_S = 9.0, 12.0  # s: the Ca event's and the dilation's search windows end
CA_EVENT_UM = 0.3  # a Ca event: the stimulated astrocyte's peak above this
CA_REST_UM, GAIN_PASSED = 0.1, 0.01  # the Ca event is over below CA_REST_UM; the dilation has passed below 1 %


def train_pairs(pairs: int, stepping: str, duration_s: float):
    """``pairs`` paired single-unit paper members (:data:`TRAIN`), compiled, radius 4 um: the run's result with
    the controls in rows ``0 .. pairs - 1`` and the stimulated members after them."""
    from ngvu_torch.cell.unit import SUBMODELS, UnitModel
    from ngvu_torch.models import RunRequest

    on = torch.arange(2 * pairs) >= pairs
    per_member = {k: torch.where(on, stim, ctrl).double() for k, (ctrl, stim) in TRAIN.items()}
    req = RunRequest(member_ids=torch.arange(pairs).repeat(2), n_units=1, duration_s=duration_s,
                     record=("radius", "ca_astro", "release_events_glu"), record_dt_ms=100.0,
                     inputs={"radius_um": 4.0}, options={"stepping": stepping}, per_member=per_member)
    ps = load_params(SUBMODELS, "paper", overrides={"stimulus.gaba_start": 1e9})
    return UnitModel().run(ps, req, compile=True, compile_vascular=False)


def train_response(t, ca_ctrl, ca_stim, r_ctrl, r_stim) -> dict[str, float]:
    """The measures of one pair (records at times ``t``, s): the stimulated astrocyte's Ca peak over the train
    onset to :data:`CA_EVENT_BY_S` (uM, s) and when its Ca is back below :data:`CA_REST_UM` after it; the
    control's Ca maximum there; the peak of the gain r_stim / r_ctrl - 1 up to :data:`GAIN_PEAK_BY_S` and when
    the gain is back below :data:`GAIN_PASSED` after it (inf where not within the run)."""
    after = lambda t0, x, below: t[(t > t0) & (x < below)][:1].tolist() or [np.inf]  # noqa: E731
    window = (t > TRAIN_FROM_S) & (t <= CA_EVENT_BY_S + 1e-9)
    i_ca = int(np.argmax(np.where(window, ca_stim, -np.inf)))
    gain = r_stim / r_ctrl - 1.0
    i_gain = int(np.argmax(np.where((t > TRAIN_FROM_S) & (t <= GAIN_PEAK_BY_S + 1e-9), gain, -np.inf)))
    return {"ca_peak_uM": float(ca_stim[i_ca]), "ca_peak_s": float(t[i_ca]),
            "ca_back_s": after(t[i_ca], ca_stim, CA_REST_UM)[0], "ca_control_max_uM": float(ca_ctrl[window].max()),
            "gain_peak": float(gain[i_gain]), "gain_peak_s": float(t[i_gain]),
            "passed_s": after(t[i_gain], gain, GAIN_PASSED)[0]}


def _pair_arrays(r, pairs: int):
    t = r.time_s.numpy()
    radius, ca = (r.variables[n][:, 0].numpy() for n in ("radius", "ca_astro"))
    return t, radius[:pairs], radius[pairs:], ca[:pairs], ca[pairs:]


def test_paper_spike_train_dilates_and_the_dilation_passes():
    """Functional hyperemia, paired (pair 0 of :func:`train_pairs`, paced, 14 s): identical before the train; the
    train triggers an astrocytic Ca event (> 0.3 uM, through spillover Glu and PLC-beta; the control stays below
    0.15 uM) that dilates the vessel by > 3 % over the control (the SMC SR uptake); the dilation passes: the gain
    is back below 1 % within 4 s of the stimulated astrocyte's Ca being back below 0.1 uM (here 2.6 s). The gain
    follows the Ca event with a lag (over 32 pairs, 15 s: 1.3-3.4 s in 29 of the 30 pairs with a Ca event whose
    dilation passed within the run, one 6.0 s; fixed step 1.4-3.2 s in all 28), while the event itself comes
    0.9-6 s after the train ends (docs/unit.md): a deadline after the train is not a property of the model (the
    former test's 8 s held for 12 of 32 pairs paced, 13 fixed). No state leaves its range (status OK)."""
    from ngvu_torch.integrate import status as st

    r = train_pairs(1, "paced", 14.0)
    assert r.status.tolist() == [st.OK, st.OK]
    t, *rows = _pair_arrays(r, 1)
    r_ctrl, r_stim, ca_ctrl, ca_stim = (x[0] for x in rows)
    before = t <= TRAIN_FROM_S + 1e-9
    assert np.array_equal(r_ctrl[before], r_stim[before]) and np.array_equal(ca_ctrl[before], ca_stim[before])
    m = train_response(t, ca_ctrl, ca_stim, r_ctrl, r_stim)
    assert m["ca_peak_uM"] > CA_EVENT_UM and m["ca_control_max_uM"] < 0.15, m
    assert m["gain_peak"] > 0.03, m
    assert m["passed_s"] - m["ca_back_s"] < 4.0, m


TRAIN_PAIRS, TRAIN_DURATION_S = 32, 15.0


def train_statistics(stepping: str) -> dict[str, np.ndarray]:
    """Per pair of :data:`TRAIN_PAIRS` over :data:`TRAIN_DURATION_S`: the Glu releases of the stimulated member
    during the train, the Ca peak and its time, the gain peak; and over the pairs with a Ca event (peak
    > 0.3 uM) whose dilation passed within the run, the lag of the gain behind the Ca (``passed_s - ca_back_s``)."""
    r = train_pairs(TRAIN_PAIRS, stepping, TRAIN_DURATION_S)
    t, r_ctrl, r_stim, ca_ctrl, ca_stim = _pair_arrays(r, TRAIN_PAIRS)
    m = [train_response(t, *x) for x in zip(ca_ctrl, ca_stim, r_ctrl, r_stim)]
    col = lambda k: np.array([x[k] for x in m])  # noqa: E731
    train = (t > TRAIN_FROM_S) & (t <= TRAIN_TO_S + 1e-9)
    lag = col("passed_s") - col("ca_back_s")
    return {"releases_in_train": r.variables["release_events_glu"][TRAIN_PAIRS:, 0].numpy()[:, train].sum(axis=1),
            "ca_peak_uM": col("ca_peak_uM"), "ca_peak_s": col("ca_peak_s"), "gain_peak": col("gain_peak"),
            "lag_s": lag[(col("ca_peak_uM") > CA_EVENT_UM) & np.isfinite(lag)]}


@pytest.mark.skipif(not LONG, reason="two compiled runs of 64 columns x 15 s (about 9 min on the 2-core CPU with warm "
                    "compiles); run with NGVU_LONG=1 -k spike_train_statistics")
def test_paced_spike_train_statistics_agree_with_the_fixed_step_within_their_sampling_error():
    """The spike-train response in distribution (32 pairs each): paced against fixed, every statistic's ensemble
    mean within 4 standard errors of the difference; in both, at least 80 % of the pairs have a Ca event, the
    mean dilation is > 5 % and the gain follows the Ca within 4 s in at least 90 % of them.
    NGVU_KEEP=FILE.json keeps the numbers."""
    fixed, paced = train_statistics("fixed"), train_statistics("paced")
    result = compare(paced, fixed)
    if os.environ.get("NGVU_KEEP"):
        Path(os.environ["NGVU_KEEP"]).write_text(json.dumps(result, indent=1))
    for name, s in result.items():
        assert abs(s["z"]) <= 4.0, (name, s)
    for stats in (fixed, paced):
        assert (stats["ca_peak_uM"] > CA_EVENT_UM).mean() >= 0.8 and stats["gain_peak"].mean() > 0.05
        assert (stats["lag_s"] < 4.0).mean() >= 0.9


@pytest.mark.parametrize("argv, text", [
    (["cell", "--preset", "seed", "--stepping", "paced"], "--stepping paced with --preset seed"),
    (["cell", "--preset", "dormanns2015", "--stepping", "fixed"], "--stepping with --preset dormanns2015"),
    (["synapse", "--preset", "seed", "--stepping", "paced"], "--stepping paced with --preset seed"),
])
def test_stepping_on_the_command_line_is_checked_before_any_work(argv, text, tmp_path, capsys):
    from ngvu_torch.cli import main

    out = tmp_path / "o.zarr"
    assert main([*argv, "--out", str(out)]) == 2
    assert text in capsys.readouterr().err and not out.exists()


def test_stepping_reaches_the_store(tmp_path):
    """``ngvu synapse --stepping fixed`` and the default of paper: the resolved option in the store's config."""
    import xarray as xr

    from ngvu_torch.cli import main

    for argv, stepping in ((["--stepping", "fixed"], "fixed"), ([], "paced")):
        out = tmp_path / f"{stepping}.zarr"
        assert main(["synapse", "--duration", "0.002", *argv, "--out", str(out), "--no-progress"]) == 0
        assert json.loads(xr.open_zarr(out).attrs["config"])["options"]["stepping"] == stepping


def test_sensor_key_slices_are_the_sensor_draws_in_order():
    """The paced step gathers the sensors' key rows by slices (no index constant in the compiled loop body):
    the same rows, in the order of _SENSOR_DRAWS, so the same random numbers as the index list."""
    from ngvu_torch.cell.synapse import _SENSOR_DRAWS, _SENSOR_SLICES, N_STREAMS_PACED

    rows = torch.arange(N_STREAMS_PACED)
    gathered = torch.cat([rows[sl] for sl in _SENSOR_SLICES])
    assert gathered.tolist() == [r for draw in _SENSOR_DRAWS for r in draw]
