"""The full 0D NGVU unit: the quadripartite synapse composed with the vascular block (Hermann et al.
Sec. 3.4, "Integration of Synapse and Vascular Components"), multirate, batched over members x units.

The synapse steps at its own dt (0.02 ms paper, 0.01 ms seed) through exchange windows of
``slow_dt_ms`` (50 ms); at each window end the vascular block takes one stiff ROS2 step of that length
with the synapse's outputs over the window:

  * astrocytic Ca (uM) -> the SMC SR uptake (paper) or the cross-bridge rates K1 = K6 (seed),
  * cleft glutamate (mM) -> NMDA / nNOS / NO,

``paper`` passes the means over the window (integrated from every synapse step, so a 1-ms release
transient counts with its real weight); ``seed`` passes the values at the window end, as the authors'
code does (its aliasing of 1-ms glutamate transients sampled every 50 ms). The vascular inputs of the
network (transmural pressure, wall shear stress) are per-unit tensors with constant defaults until
the coupled loop supplies them. ``dormanns2015``/``dormanns2016`` run the vascular block alone under
the K+ (and glutamate) protocols of those papers.
"""

from __future__ import annotations

import torch
from tqdm.auto import tqdm

from ..errors import ConfigError
from ..integrate import rng, splitting
from ..integrate import status as st
from . import synapse as syn_mod
from . import vascular as vas_mod

SUBMODELS = syn_mod.SUBMODELS + vas_mod.SUBMODELS
VARIABLES = syn_mod.VARIABLES | vas_mod.OBSERVABLES
SLOW_DT_MS = 50.0  # exchange window (authors' code: 0.05 s)


def _per_unit(value, members: int, n_units: int, dtype, device, name: str) -> torch.Tensor:
    """A scalar, ``[n_units]`` or ``[members, n_units]`` input as a ``[members * n_units]`` vector."""
    t = torch.as_tensor(value, dtype=dtype, device=device)
    if t.dim() == 0:
        t = t.expand(members, n_units)
    elif t.dim() == 1 and t.numel() == n_units:
        t = t.expand(members, n_units)
    if tuple(t.shape) != (members, n_units):
        raise ConfigError(f"input {name}: shape {tuple(t.shape)} does not fit {members} members x {n_units} units")
    return t.reshape(-1)


class UnitModel:
    """The full unit behind :class:`ngvu_torch.models.BatchModel` (model name ``unit``).

    ``RunRequest.inputs`` may hold ``radius_um`` (initial / segment radius, default 4.5 um),
    ``p_transmural`` (Pa) and ``wss`` (Pa), each scalar, ``[n_units]`` or ``[members, n_units]``.
    """

    name = "unit"
    submodels = SUBMODELS
    presets = vas_mod.PRESETS
    variables = VARIABLES

    def run(self, params, request, compile: bool = False, slow_dt_ms: float = SLOW_DT_MS,
            compile_vascular: bool | None = None, **option_changes):
        """Run the request. ``compile``: compile the synapse interval and (unless ``compile_vascular`` is
        False) the vascular right-hand side; ``option_changes`` override the synapse options of the
        preset (e.g. ``events=False, noise=False`` for the deterministic unit)."""
        from ..models import RunResult

        preset = params.preset
        vas = vas_mod.Vascular(params, preset)
        vascular_only = preset.startswith("dormanns")
        allowed = vas_mod.OBSERVABLES if vascular_only else VARIABLES
        unknown = [n for n in request.record if n not in allowed]
        if unknown:
            raise ConfigError(f"unknown recorded variable(s) {unknown} for preset {preset}; allowed: "
                              f"{', '.join(allowed)}")
        members, n_units = request.member_ids.numel(), request.n_units
        batch = members * n_units
        dev, dtype = request.device, request.dtype
        ratio = request.record_dt_ms / slow_dt_ms
        if request.record_dt_ms <= 0 or abs(ratio - round(ratio)) > 1e-9:
            raise ConfigError(f"--record-dt {request.record_dt_ms} ms must be a positive multiple of the "
                              f"vascular exchange step {slow_dt_ms} ms")
        n_windows, every = syn_mod.steps_for(request.duration_s, slow_dt_ms, request.record_dt_ms)
        inputs = dict(request.inputs)
        radius = _per_unit(inputs.pop("radius_um", 4.5), members, n_units, dtype, dev, "radius_um")
        cols = syn_mod.batch_columns(request, batch)
        pv = vas.param_table(batch, {k: v for k, v in cols.items() if k in vas.param_names} or None,
                             dtype=dtype, device=dev)
        net_inputs = {k: _per_unit(v, members, n_units, dtype, dev, k) for k, v in inputs.items()}
        unknown_in = set(net_inputs) - {"p_transmural", "wss"}
        if unknown_in:
            raise ConfigError(f"unknown unit input(s) {sorted(unknown_in)}; allowed: radius_um, p_transmural, wss")
        yv = vas.init_state(pv, radius, net_inputs or None)
        if compile if compile_vascular is None else compile_vascular:
            vas.compile()
        code = torch.zeros(batch, dtype=torch.int8, device=dev)
        dt_s = slow_dt_ms * 1e-3
        n_rec = n_windows // every
        rec = {n: torch.empty(batch, n_rec, dtype=dtype, device=dev) for n in request.record}
        protocol = vas_mod.DormannsProtocol(int(preset[-4:])) if vascular_only else None
        if not vascular_only:
            syn = syn_mod.Synapse(params, syn_mod.options_for(preset, **option_changes))
            dt = request.dt_ms or syn.options.default_dt_ms
            syn.check_dt(dt)
            n_fast = int(round(slow_dt_ms / dt))
            if abs(n_fast * dt - slow_dt_ms) > 1e-9 * slow_dt_ms:
                raise ConfigError(f"--dt {dt} ms must divide the exchange step {slow_dt_ms} ms")
            ps = splitting.pad_columns(syn.param_table(
                batch, {k: v for k, v in cols.items() if k in syn.param_names} or None, dtype=dtype, device=dev),
                batch)
            ys = splitting.pad_columns(syn.init_state(batch, dtype=dtype, device=dev), batch)
            keys = splitting.pad_columns(
                rng.stream_keys(request.seed, request.member_ids.to(dev), n_units, syn_mod.N_STREAMS), batch)
            lo, hi = syn_mod.SCHEMA.bounds(dtype, dev)
            stepper = syn.stepper(dt, compile)
            names = [n for n in request.record if n in syn_mod.VARIABLES and n not in syn_mod.EVENT_VARIABLES]
            events = torch.zeros(2, batch, dtype=dtype, device=dev)
            syn_code = torch.zeros(ys.shape[1], dtype=torch.int8, device=dev)
        bar = tqdm(total=n_windows, desc=f"unit ({preset})", unit="window", disable=not request.progress,
                   mininterval=0.5, leave=False)
        for w in range(n_windows):
            if vascular_only:
                u = protocol.window(w * dt_s, dt_s, yv[0])
            else:
                ys, syn_code, _, sums = splitting.run(
                    stepper, ys, ps, keys, n_steps=n_fast, record_every=n_fast, observe=lambda y, p: {},
                    lo=lo, hi=hi, n_counts=4, k0=w * n_fast, code=syn_code)
                sums = sums[:, :batch, 0]
                events += sums[:2]
                code = st.merge(code, syn_code[:batch])
                if syn.options.seed:  # authors: values at the window end
                    ca, glu = ys[syn_mod.SCHEMA.idx["astro_ca"], :batch], ys[syn_mod.SCHEMA.idx["glu_cleft"], :batch]
                else:  # paper: means over the window
                    ca, glu = sums[2] / n_fast, sums[3] / n_fast
                u = {"ca_astro": ca * 1e-3, "glu_cleft": glu}
            yv, code = vas.advance(yv, pv, u | net_inputs, dt_s, code)
            if (w + 1) % every == 0:
                r = (w + 1) // every - 1
                obs = vas.observables(yv)
                if not vascular_only:
                    obs |= syn_mod.observe(syn, ys, ps, names)
                    for j, n in enumerate(syn_mod.EVENT_VARIABLES):
                        obs[n] = events[j].clone()
                    events.zero_()
                for n in request.record:
                    rec[n][:, r] = obs[n][:batch]
            bar.update(1)
        bar.close()
        shape = (members, n_units, -1)
        t = torch.arange(1, n_rec + 1, dtype=torch.float64) * (every * dt_s)
        return RunResult(time_s=t, variables={n: v.reshape(shape) for n, v in rec.items()},
                         status=st.per_member(code, n_units))
