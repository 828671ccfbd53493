"""Event-paced stepping of the ``paper`` synapse (issue 15): the stochastic laws at any step, the stimulus
edges, agreement with the fixed 0.02-ms step on the deterministic parts, and bitwise member invariance.

References: scipy's matrix exponential of the sensor chain, the Poisson law 1 - exp(-lambda dt), a
brute-force scan of the stimulus current, and the fixed-step run of the same model.
"""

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


@pytest.mark.parametrize("c_nM, horizon_ms", [(100.0, 3.0), (5000.0, 0.5), (20000.0, 0.2)])
def test_sensor_paths_give_the_exact_chain_law(c_nM, horizon_ms):
    """Paced sensor steps (a two-transition path per step, the step ending by its last transition or earlier at
    an arbitrary limit, as the step rule cuts steps) from state 1 to a horizon: the end states have the law of row 1 of scipy's expm(Q T) of the 7-state chain
    (state 7 returns at rate delta: the refractory case)."""
    R = _release_params()
    kon, koff, gamma, delta = (float(R[n]) for n in ("kon", "koff", "gamma", "delta"))
    Q = np.zeros((7, 7))
    for i in range(7):
        x = i + 1
        fwd = (6 - x) * kon * c_nM if x <= 5 else (gamma if x == 6 else 0.0)
        bwd = delta if x == 7 else (x - 1) * koff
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
        if not bool((t < horizon_ms).any()):
            break
        draws = [tuple(torch.rand(N, generator=g, dtype=torch.float64) for _ in range(2)) for _ in range(2)]
        states, times = release.sensor_path(x, c, draws, R)
        limit = torch.rand(N, generator=g, dtype=torch.float64) * horizon_ms / 3  # other reasons to end a step
        dt = torch.minimum(torch.minimum(times[-1], limit), horizon_ms - t).clamp(min=0.0)
        x = release.sensor_at(states, times, dt)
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
