"""Current stimulus of the pre-synaptic neurons: pulse trains, regular spiking and bursts.

One formula covers the three protocols (t, times in ms): bursts of ``burst_n`` square pulses of
``amplitude`` (uA/cm^2) and ``width``, ``burst_isi`` apart, repeated every ``period`` from
``start``; no pulse starts at or after ``stop``. ``burst_n = 1`` is a pulse train (the authors' code:
4 ms, 10 uA/cm^2 every 10 s for Glu and every 8 s for GABA); regular spiking at f Hz is a pulse train
with period 1000/f ms. A pulse is on for ``0 <= t - t_pulse <= width`` (inclusive, as in the
authors' ``mod(t, period) <= 4``).
"""

from __future__ import annotations

import torch


def current(t: torch.Tensor, S, prefix: str) -> torch.Tensor:
    """I_app (uA/cm^2) at time ``t`` (ms, float64 tensor) for neuron ``prefix`` (``glu``/``gaba``)."""
    g = lambda name: getattr(S, f"{prefix}_{name}").to(torch.float64)  # noqa: E731
    tau = t - g("start")
    j = torch.floor(tau / g("period"))
    tb = tau - j * g("period")
    i = torch.floor(tb / g("burst_isi"))
    i = torch.where(g("burst_n") <= 1.0, torch.zeros_like(i), i)
    tp = tb - i * g("burst_isi")
    t_pulse = g("start") + j * g("period") + i * g("burst_isi")
    on = (tau >= 0) & (i < g("burst_n")) & (tp <= g("width")) & (t_pulse < g("stop"))
    return torch.where(on, g("amplitude"), torch.zeros_like(tau))


def next_edge(t: torch.Tensor, S, prefix: str) -> torch.Tensor:
    """The first time (ms, float64) after ``t`` at which :func:`current` of ``prefix`` switches: the end of
    the pulse that is on at ``t``, else the start of the next pulse (``inf`` where none starts before
    ``stop``). The event-paced stepping ends a step there, so no pulse is stepped over."""
    g = lambda name: getattr(S, f"{prefix}_{name}").to(torch.float64)  # noqa: E731
    start, period, isi, n, width = g("start"), g("period"), g("burst_isi"), g("burst_n"), g("width")
    tau = t - start
    j = torch.floor(tau / period).clamp(min=0.0)
    i = torch.where(n <= 1.0, torch.zeros_like(tau), torch.floor((tau - j * period) / isi))
    t_pulse = start + j * period + i * isi
    pulse_end = t_pulse + width
    on_until = torch.where((tau >= 0) & (i < n) & (pulse_end > t) & (t_pulse < g("stop")), pulse_end, torch.inf)
    # the next start: the next pulse of this burst, else the first of the next period (or the first of all)
    later = torch.where((n > 1.0) & (i + 1.0 < n), t_pulse + isi, start + (j + 1.0) * period)
    nxt = torch.where(tau < 0, start, torch.where(later > t, later, later + period))
    nxt = torch.where(nxt < g("stop"), nxt, torch.inf)
    return torch.minimum(on_until, nxt)
