"""Vesicle release: Bollmann Ca sensor per docked vesicle, spontaneous Poisson release,
Tsodyks-Markram recycling and the cleft transmitter (Hermann et al. Sec. 3.2; Tewari & Majumdar 2012).

Units: ms, nM (bouton Ca), mM (cleft). Per bouton and docked vesicle (n_v = 2) one 7-state sensor
(Bollmann et al. 2000, Science 289:953): states 1..6 carry 0..5 bound Ca, state 7 is the isomerised,
fusion-competent state:

    1 -5 kon c-> 2 -4 kon c-> 3 -3 kon c-> 4 -2 kon c-> 5 -kon c-> 6 -gamma-> 7
    2 -koff-> 1, 3 -2 koff-> 2, 4 -3 koff-> 3, 5 -4 koff-> 4, 6 -5 koff-> 5, 7 -delta-> 6

Spontaneous release: k ~ Poisson(lambda(c) dt), lambda(c) = a3/(1 + exp((a1 - c)/a2)).
Recycling and cleft (Tsodyks & Markram 1997; I = 1 - R - E):

    dR/dt = I/tau_rec - f_r R,   dE/dt = f_r R - E/tau_inact,   dg/dt = n_v g_v E - g_c g

Two release laws (the presets differ here, see docs/synapse.md):
  * ``rate`` (paper): every fused vesicle moves the fraction ``u_vesicle`` of R into E at once, so
    the released amount and the Poisson rate (events per ms) do not depend on dt. A vesicle fuses
    when its sensor is in state 7 and the refractory period is over (the sensor of a fused vesicle
    restarts unbound), or by a spontaneous event.
  * ``seed_step`` (authors' code, ``authors_step=True`` below): f_r = 0.5 or 1 per ms is held for
    one step (the released amount is f_r dt R), the Poisson mean per step is a3 dt_ref/(1 + ...)
    with dt_ref = :data:`AUTHORS_DT_MS` whatever dt is, and the branch rules of the authors'
    ``quad_step_once.m`` apply.
"""

from __future__ import annotations

import torch

from ..integrate.rng import poisson_small
from ..state import Var

STATES = (
    Var("R", "1", -1e-6, 1.0 + 1e-6, "releasable vesicle resources"),
    Var("E", "1", -1e-6, 1.0 + 1e-6, "effective (released) resources"),
    Var("cleft", "mM", -1e-9, 1e3, "cleft transmitter"),
    Var("x1", "1", 1.0, 7.0, "Ca sensor state of vesicle 1"),
    Var("x2", "1", 1.0, 7.0, "Ca sensor state of vesicle 2"),
    Var("t_since", "ms", -1e7, 1e7, "time since the last release (refractory clock)"),
)

AUTHORS_DT_MS = 0.01  # ms, the authors' synapse (RK4) step: their Poisson mean is per step of this length
T_SINCE_MAX = 1e6  # ms, cap of the refractory clock (any value >> t_refr: "long expired")


def recycling_drift(s, R: dict, f_r):
    """``(a, b)`` for R, E and the cleft (``R`` holds this transmitter's release parameters)."""
    return {
        "R": ((1.0 - s.E) / R["tau_rec"], 1.0 / R["tau_rec"] + f_r),
        "E": (f_r * s.R, 1.0 / R["tau_inact"] + 0.0 * s.E),
        "cleft": (R["n_v"] * R["g_v"] * s.E, R["g_c"] + 0.0 * s.E),
    }


def sensor_rates(x: torch.Tensor, c: torch.Tensor, kon, koff, gamma, delta):
    """Forward and backward transition rates (1/ms) out of sensor state ``x`` at Ca ``c`` (nM)."""
    fwd = torch.where(x <= 5.0, (6.0 - x) * kon * c, torch.where(x == 6.0, gamma + 0.0 * c, 0.0 * c))
    bwd = torch.where(x == 7.0, delta + 0.0 * c, (x - 1.0) * koff)
    return fwd, bwd


def sensor_step(x, c, u, dt, R: dict, linear: bool):
    """Next sensor state from one uniform ``u``.

    ``linear``: transition probabilities rate*dt (authors' code: backward if u < p_b, forward if
    u >= 1 - p_f). Otherwise the exit probability is 1 - exp(-(f + b) dt), split in proportion to the
    rates, which stays a probability at any dt.
    """
    fwd, bwd = sensor_rates(x, c, R["kon"], R["koff"], R["gamma"], R["delta"])
    if linear:
        p_b, p_f = bwd * dt, fwd * dt
        return x - (u < p_b).to(x.dtype) + (u >= 1.0 - p_f).to(x.dtype)
    tot = fwd + bwd
    leave = -torch.expm1(-tot * dt)
    frac_b = torch.where(tot > 0, bwd / torch.where(tot > 0, tot, 1.0), 0.0)
    back = u < leave * frac_b
    forward = (u >= leave * frac_b) & (u < leave)
    return x - back.to(x.dtype) + forward.to(x.dtype)


def sensor_clock(x, c, u, R: dict):
    """Waiting time (ms) of a sensor in state ``x`` until its next transition at frozen Ca ``c`` (nM), drawn from
    one uniform ``u``: ``-ln(u) / (f + b)`` with the rates of :func:`sensor_rates` (exponential, exact for the
    continuous-time chain; ``inf`` where no transition leaves ``x``)."""
    fwd, bwd = sensor_rates(x, c, R["kon"], R["koff"], R["gamma"], R["delta"])
    tot = fwd + bwd
    return torch.where(tot > 0, -torch.log(u) / torch.where(tot > 0, tot, 1.0), torch.inf)


def sensor_move(x, c, u, R: dict):
    """The next state of a sensor in state ``x`` at a transition: back with probability ``b / (f + b)``, else
    forward, from one uniform ``u``."""
    fwd, bwd = sensor_rates(x, c, R["kon"], R["koff"], R["gamma"], R["delta"])
    return x + torch.where(u * (fwd + bwd) < bwd, -1.0, 1.0).to(x.dtype)


def sensor_path(x, c, draws, R: dict):
    """The next ``len(draws)`` transitions of a sensor in state ``x`` at frozen Ca ``c``: ``(states, times,
    horizon)``, ``states[i]`` the state after the i-th transition (``states[0] = x``), ``times[i]`` the time (ms)
    of transition i + 1 from now, and ``horizon`` the time up to which the path is known and fusion-free: the
    last transition, or the first arrival in the fusion-competent state 7 if earlier (a step ends there, so a
    vesicle whose refractory period is over fuses on arrival). ``draws`` holds one uniform pair (clock,
    direction) per transition (:func:`sensor_clock`, :func:`sensor_move`). Exact: the Gillespie path of the chain."""
    states, times, t = [x], [], torch.zeros_like(c)
    horizon = torch.full_like(c, torch.inf)
    for u_clock, u_dir in draws:
        t = t + sensor_clock(states[-1], c, u_clock, R)
        states.append(sensor_move(states[-1], c, u_dir, R))
        times.append(t)
        horizon = torch.where((states[-1] == 7.0) & (states[-2] != 7.0), torch.minimum(horizon, t), horizon)
    return states, times, torch.minimum(horizon, t)


def sensor_at(states, times, dt):
    """The state at ``dt`` (ms) of a :func:`sensor_path` with ``dt`` at most its horizon."""
    x = states[0]
    for s, t in zip(states[1:], times):
        x = torch.where(t <= dt, s, x)
    return x


def spontaneous_mean(c, R: dict, dt, authors_step: bool):
    """Poisson mean of spontaneous events in one step (``authors_step``: per authors' step, whatever dt)."""
    rate = R["a3"] / (1.0 + torch.exp((R["a1"] - c) / R["a2"]))
    return rate * (AUTHORS_DT_MS if authors_step else dt)


def release_events(s, c, v, dt, u_x1, u_x2, u_pois, R: dict, authors_step: bool, v_thresh, sensors=None):
    """One step of the discrete release machinery.

    Returns ``(x1, x2, t_since, f_r, jump, n_vesicles)``: new sensor states, the refractory clock at
    the step end, the rate f_r (1/ms) to hold over this step (``authors_step``: the ``seed_step`` law),
    the fraction of R moved to E at once (``rate`` law) and the number of vesicles released. ``sensors`` (``rate``
    law): the sensor states at the step end, already moved (the event-paced step, :func:`sensor_move`), instead
    of :func:`sensor_step` from ``u_x1``, ``u_x2``; a vesicle fuses in state 7 where the refractory period is
    over at the step start, and the refractory clock restarts at the step end. The authors' clock is
    ``|t - t_last| > t_refr``; ``t_since = t - t_last`` keeps their initial values (t_last = 1000 ms
    for Glu, 0 for GABA) without storing absolute times.
    """
    refractory_over = s.t_since.abs() > R["t_refr"]
    k = poisson_small(spontaneous_mean(c, R, dt, authors_step), u_pois, kmax=3)
    if authors_step:
        ready = (s.x1 == 7.0).to(c.dtype) + (s.x2 == 7.0).to(c.dtype)
        x1 = sensor_step(s.x1, c, u_x1, dt, R, linear=True)
        x2 = sensor_step(s.x2, c, u_x2, dt, R, linear=True)
        below = v <= v_thresh
        two_pois = below & refractory_over & (k == 2.0)
        one_pois = below & refractory_over & (k == 1.0)
        one_sens = ~below & refractory_over & (ready == 1.0)
        two_sens = ~below & refractory_over & (ready == 2.0)
        n = torch.where(two_pois | two_sens, 2.0, torch.where(one_pois | one_sens, 1.0, 0.0)).to(c.dtype)
        reset = one_pois | one_sens | two_sens
        f_r = n * R["f_single"]
        jump = torch.zeros_like(c)
    else:
        if sensors is not None:
            x1, x2 = sensors
        else:
            x1 = sensor_step(s.x1, c, u_x1, dt, R, linear=False)
            x2 = sensor_step(s.x2, c, u_x2, dt, R, linear=False)
        fuse1 = refractory_over & (x1 == 7.0)
        fuse2 = refractory_over & (x2 == 7.0)
        evoked = fuse1.to(c.dtype) + fuse2.to(c.dtype)
        n = torch.where(refractory_over, torch.clamp(evoked + k, max=R["n_v"]), 0.0 * c)
        x1 = torch.where(fuse1, 1.0, x1)
        x2 = torch.where(fuse2, 1.0, x2)
        reset = n > 0
        f_r = torch.zeros_like(c)
        jump = n * R["u_vesicle"]
    if sensors is None:  # fixed step: the release at the step start
        t_since = torch.clamp(torch.where(reset, 0.0 * c, s.t_since) + dt, max=T_SINCE_MAX)
    else:  # paced step: the release at the step end, where R -> E moves
        t_since = torch.clamp(torch.where(reset, 0.0 * c, s.t_since + dt), max=T_SINCE_MAX)
    return x1, x2, t_since, f_r, jump, n
