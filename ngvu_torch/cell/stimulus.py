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
