"""Chunked batched ensemble runs: one chunk of members = one model batch = one store region.

``run_ensemble`` prepares (or resumes) the store, then runs every incomplete chunk, locally in turn
or as dask tasks (:mod:`.distributed`). A chunk (``run_chunk``) reads its rows of the sampled design
from the store, runs the model through the shared time loop (:func:`ngvu_torch.simulation.run`, via
``model.run``) on the spec's device, compiled as the spec says, with the GLOBAL member ids (so its
random numbers do not depend on the chunking), computes the QoIs on the device, masks the outputs of
failed members (status != OK -> NaN), and writes its region, marked complete last. Compiled steps
are cached per process, so a process (or dask worker) compiles once per model configuration.
"""

from __future__ import annotations

import contextlib
import shutil
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import torch
from tqdm import tqdm

from ..errors import ConfigError
from ..integrate import status as st
from ..models import RunRequest
from .sampling import sample
from .store import STATUS_FLAGS, EnsembleStore

PHASES = ("read", "model", "qoi", "write")  # timing of one chunk, s


def _sync(device: str) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def run_chunk(spec, model, params, index: int) -> tuple[np.ndarray, dict[str, float]]:
    """Run chunk ``index`` of ``spec`` and write it to ``spec.out``; returns (statuses, phase times)."""
    clock = [time.perf_counter()]

    def lap():
        _sync(spec.device)
        clock.append(time.perf_counter())

    store = EnsembleStore(spec.out)
    sl = spec.chunk(index)
    member_sample, unit_sample = store.read_sample(sl)
    kw = {"dtype": spec.torch_dtype, "device": spec.device}
    request = RunRequest(
        member_ids=torch.arange(sl.start, sl.stop, dtype=torch.int64), n_units=spec.n_units,
        duration_s=spec.duration_s, record=spec.model_variables(), record_dt_ms=spec.record_dt_ms,
        seed=spec.seed, dt_ms=spec.dt_ms,
        per_member={p.name: torch.as_tensor(member_sample[:, j], **kw) for j, p in enumerate(spec.member_params())},
        per_unit={p.name: torch.as_tensor(unit_sample[..., j], **kw) for j, p in enumerate(spec.unit_params())},
        inputs={k: torch.tensor(v, **kw).expand(_size(sl), -1) for k, v in spec.inputs.items()},
        device=spec.device, dtype=spec.torch_dtype, options=dict(spec.options), compile=spec.compile)
    lap()
    result = model.run(params, request)
    lap()
    times = store.time()
    got = result.time_s.detach().cpu().double().numpy()
    if got.size != times.size or not np.allclose(got, times, rtol=1e-12, atol=1e-9):
        raise RuntimeError(f"model {spec.model} recorded {got.size} times, not the store's record grid "
                           f"({times.size} points every {spec.record_dt_ms:g} ms from {times[0]:g} s)")
    t = torch.as_tensor(times, **kw)
    status = result.status.to(device=spec.device, dtype=torch.int8)
    ok = ~st.fatal(status)  # NO_POLE members keep valid outputs
    variables = {k: v.to(**kw) for k, v in result.variables.items()}
    outputs = {name: variables[name] for name in spec.record}
    for q in spec.qois:
        outputs[q.name] = q.compute(t, variables, spec.record_dt_ms * 1e-3)
    outputs = {k: torch.where(ok.view((-1,) + (1,) * (v.dim() - 1)), v, torch.nan).cpu().numpy()
               for k, v in outputs.items()}
    status = status.cpu().numpy()
    lap()
    store.write_chunk(index, sl, outputs, status)
    lap()
    return status, dict(zip(PHASES, np.diff(clock)))


@dataclass
class EnsembleSummary:
    """What a run did: members by status, chunks computed/skipped, phase times (s), wall time (s)."""

    path: str
    members: int
    status_counts: dict[str, int]
    chunks_run: int
    chunks_skipped: int
    wall_s: float
    phases: dict[str, float] = field(default_factory=dict)
    repaired: dict[int, list[str]] = field(default_factory=dict)  # damaged chunk -> variables, recomputed
    statuses: list[int] = field(default_factory=list)  # every member's code

    @property
    def failed(self) -> int:
        return int(st.fatal(torch.as_tensor(self.statuses, dtype=torch.int8)).sum())

    def text(self) -> str:
        counts = f"ok {self.status_counts.get(st.NAMES[st.OK], 0)}" + st.summary(self.statuses)
        busy = sum(self.phases.values())
        share = ", ".join(f"{k} {100 * v / busy:.1f} %" for k, v in self.phases.items()) if busy else "-"
        repaired = "".join(f"; recomputed damaged chunk {c} ({', '.join(v)})" for c, v in self.repaired.items())
        return (f"{self.path}: {self.members} members ({counts}); chunks run {self.chunks_run}, "
                f"already complete {self.chunks_skipped}{repaired}; wall {self.wall_s:.2f} s (chunk time: {share})")


def run_ensemble(spec, *, overwrite: bool = False, progress: bool = True, workers: int | None = None,
                 scheduler: str | None = None) -> EnsembleSummary:
    """Run (or resume) ``spec`` into ``spec.out``; ``workers``/``scheduler`` run the chunks on dask."""
    start = time.perf_counter()
    model, params = spec.load()
    with contextlib.ExitStack() as stack:
        stack.enter_context(EnsembleStore(spec.out).lock())  # before prepare: --overwrite removes the store
        client = None
        if workers or scheduler:
            from .distributed import dask_client

            client = stack.enter_context(dask_client(workers, scheduler))  # connect before writing
        store = EnsembleStore.prepare(spec, model, lambda: sample(spec), overwrite=overwrite)
        report = store.verify()
        if report.missing_variables:
            raise ConfigError(f"--out {store.path}: {'; '.join(report.problems()[:len(report.missing_variables)])}; "
                              "a lost array cannot be refilled chunk by chunk: rebuild the store with --overwrite")
        store.mark_incomplete(report.damaged)
        todo = store.incomplete_chunks()
        if client is not None:
            from .distributed import run_chunks_dask

            results = run_chunks_dask(client, run_chunk, spec, model, params, todo)
        else:
            results = (run_chunk(spec, model, params, i) for i in todo)
        try:
            phases = _drain(spec, results, spec.members - sum(_size(spec.chunk(i)) for i in todo), progress)
        except ConfigError:  # the model refused the request (e.g. its record grid): leave nothing behind
            if store.created and len(store.incomplete_chunks()) == spec.n_chunks:
                shutil.rmtree(store.path)
            raise
        store.consolidate()
    codes = store.statuses()
    counts = {STATUS_FLAGS.get(c, f"code {c}"): n for c, n in sorted(Counter(codes.tolist()).items())}
    return EnsembleSummary(str(spec.out), spec.members, counts, len(todo), spec.n_chunks - len(todo),
                           time.perf_counter() - start, phases, report.damaged, codes.tolist())


def _size(sl: slice) -> int:
    return sl.stop - sl.start


def _drain(spec, results, done: int, progress: bool) -> dict[str, float]:
    """Consume chunk results with a progress bar (members done, members/s, ETA, failures)."""
    phases = dict.fromkeys(PHASES, 0.0)
    failed = 0
    with tqdm(total=spec.members, initial=done, unit="member", desc=f"ensemble {spec.model}",
              disable=not progress, dynamic_ncols=True) as bar:
        for status, times in results:
            for k, v in times.items():
                phases[k] += v
            failed += int(st.fatal(torch.as_tensor(status)).sum())
            bar.update(status.size)
            bar.set_postfix(failed=failed)
    return phases
