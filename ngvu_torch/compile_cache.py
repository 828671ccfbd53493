"""Compiling the hot loops: a persistent compile cache, the "compile when it pays" rule, and the fallback
to eager stepping where compiling fails.

**Cache.** Before the first compile the package points torch inductor at a directory in the user's cache,
``pooch.os_cache("ngvu-torch")/inductor`` (``~/.cache/ngvu-torch/inductor`` on Linux; under
``$NGVU_CACHE_DIR/inductor`` where that is set), unless the user set ``TORCHINDUCTOR_CACHE_DIR`` (torch's
default is a folder in ``/tmp``, lost at reboot). Inductor keeps its FX graph cache, the compiled C++
kernels and wrappers, and the autotune results there. The synapse interval is one ``while_loop``, a
higher-order op that inductor does not cache by default; :func:`enable` marks it cacheable for this torch
version (its body and condition graphs are part of the cache key: the pickled graph module carries their
code), so a second process on the same machine skips lowering and C++ compilation and pays only the
tracing (measurements in docs/unit.md, "Performance").

**When it pays.** :func:`pays` is the rule of ``compile="auto"``: compile when the expected eager time
exceeds the expected compile time plus the expected compiled time. The drivers give the costs from
constants measured on the project's CPU (``benchmarks/compile_cost.py``; the cold compile time, so the
choice is the same on every machine and every run of a request: eager and compiled steps may differ in
the last bits).

**Scalar C++ for the synapse.** The synapse's interval loops ask inductor for scalar C++ kernels
(:data:`SCALAR_CPP`, ``cpp.simdlen = 1``): they compile in half the time of its vectorized ones (AVX2 on the
project's CPU) and step 7-18 % slower (``benchmarks/compile_cost.py --simd`` and ``--vectorized``, cold cache:
the paced loop 65 s against 128 s to compile, 1.16 against 1.08 ms per simulated ms at 50 columns, 6.29 against
5.64 at 1024; the fixed-step loop 39.7 s against 61.3 s, 98.5 against 83.4 us a step at 64). A cold compile thus
costs more than the vectorized steps save in any run shorter than about 12 min of stepping, the quick start's
included (its synapse compile is 62 s shorter). The vascular right-hand side stays vectorized: scalar, it
compiled in 20.4 s against 27.8 s but its window took 42.9 ms against 31.9 ms. One choice per compiled function,
for every batch width, keeps a column's result independent of the width (chunk invariance, bitwise).

**Fallback.** :class:`CompileOrEager` runs the compiled function and, where compiling fails (no C++
compiler, an inductor error), warns once per process (:class:`CompileFallbackWarning`, naming the reason)
and runs the eager function instead, from the same inputs: the results are those of ``compile=False``.
After a failure nothing else is compiled in the process.

**Graphs per function.** :func:`enable` raises dynamo's ``recompile_limit`` to at least :data:`RECOMPILE_LIMIT`:
every batch width a stepper gathers into is a graph of its own (static shapes), more than dynamo's default of 8
for the widest batches.
"""

from __future__ import annotations

import contextlib
import gc
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import torch

ENV = "TORCHINDUCTOR_CACHE_DIR"
SCALAR_CPP = {"cpp.simdlen": 1}  # inductor options of the synapse's interval loops: scalar C++ (module docstring)
# graphs dynamo keeps per compiled function (its default: 8): one per batch width and state rank, and the
# steppers gather their moving columns into widths 32 x 4^j below the batch's (a batch of 16384 also steps
# 8192, 2048, 512, 128 and 32 wide; the vascular rhs has two ranks), beyond which it would silently run eagerly
RECOMPILE_LIMIT = 64
_failed: str | None = None  # why compiling failed in this process; then every compiled function runs eagerly


class CompileFallbackWarning(RuntimeWarning):
    """Compiling failed; the run goes on eagerly with the results of ``compile=False``."""


def _user_set() -> str | None:
    """``$TORCHINDUCTOR_CACHE_DIR`` where the user set it: not where it holds torch's own ``/tmp`` default, which
    inductor writes into the environment the first time it looks up its cache (before :func:`enable` where
    something compiled or imported inductor's code cache first)."""
    value = os.environ.get(ENV)
    if not value:
        return None
    try:
        from torch._inductor.runtime.cache_dir_utils import default_cache_dir
    except ImportError:  # a torch without that module: every value counts as the user's
        return value
    return None if os.path.abspath(value) == os.path.abspath(default_cache_dir()) else value


def cache_dir() -> Path:
    """The persistent inductor cache: ``$TORCHINDUCTOR_CACHE_DIR`` where the user set it, else the user's
    ngvu-torch cache (:func:`ngvu_torch.data.user_cache_dir`) ``/inductor``."""
    if _user_set():
        return Path(os.environ[ENV])
    from .data import user_cache_dir

    return user_cache_dir("inductor")


def enable() -> Path | None:
    """Point inductor at :func:`cache_dir` (unless the user set ``TORCHINDUCTOR_CACHE_DIR``) and let it cache the
    ``while_loop`` graphs of the stepper; returns the directory (None where the user cache cannot be created:
    then torch's default stays). Call before the first compile."""
    from .errors import ConfigError

    try:
        path = cache_dir()
    except ConfigError:
        path = None
    else:
        os.environ[ENV] = str(path)
    import torch._dynamo.config as dynamo_config
    import torch._inductor.config as inductor_config

    inductor_config.unsafe_marked_cacheable_functions.setdefault("torch.ops.higher_order.while_loop",
                                                                 torch.__version__)
    dynamo_config.recompile_limit = max(dynamo_config.recompile_limit, RECOMPILE_LIMIT)
    return path


@dataclass(frozen=True)
class StepCost:
    """Measured wall time of one step (or window) at a padded batch ``width``: ``fixed + per_column * width`` s."""

    fixed: float
    per_column: float

    def __call__(self, batch: int) -> float:
        """The cost at ``batch`` columns, padded like the steppers pad them
        (:func:`ngvu_torch.integrate.splitting.padded_width`)."""
        from .integrate.splitting import padded_width  # splitting imports this module

        return self.fixed + self.per_column * padded_width(batch)


def pays(eager_s: float, compiled_s: float, compile_s: float) -> bool:
    """``compile="auto"``: compile when the expected eager time exceeds the compile time plus the compiled run
    time, ``eager_s > compile_s + compiled_s`` (all in s)."""
    return eager_s > compile_s + compiled_s


class CompileOrEager:
    """``torch.compile(fn, **options)`` that runs ``eager`` (default ``fn``) where compiling fails.

    The first failure in the process warns once (:class:`CompileFallbackWarning`, with the reason) and switches
    every :class:`CompileOrEager` of the process to its eager function, so nothing is compiled again."""

    def __init__(self, fn, eager=None, **options):
        enable()
        self.eager = eager or fn
        self.compiled = torch.compile(fn, **options)

    def __call__(self, *args):
        global _failed
        if _failed is None:
            try:
                return self.compiled(*args)
            except Exception as e:  # noqa: BLE001 - any compiler failure; a real error recurs in the eager call
                _failed = _reason(e)
                warnings.warn(f"torch.compile failed ({_failed}); running eagerly instead (the results of "
                              "compile=False, slower)", CompileFallbackWarning, stacklevel=2)
        return self.eager(*args)


@contextlib.contextmanager
def collector_paused():
    """Python's cyclic garbage collector off while a run traces its compiled graphs (``with`` around the first
    interval): dynamo's tracing builds ~1e6 short-lived objects, and the collector's full passes over the growing
    heap took 1.0-1.1 s of a 16-s run of 25 paper units (gc callbacks: 9 full collections, each longer than the
    last), with the cache warm; paused, the peak memory grew by 10 MB. On exit the collector is on again where it
    was on before, and its next pass collects what tracing left."""
    was_on = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_on:
            gc.enable()


def _reason(e: Exception) -> str:
    """``Type: first line`` of the root error (inductor wraps it in ``BackendCompilerFailed``)."""
    root = getattr(e, "inner_exception", None) or e.__cause__ or e
    lines = [ln.strip() for ln in str(root).splitlines() if ln.strip()]
    return f"{type(root).__name__}: {lines[0] if lines else '-'}"[:300]


def failed() -> str | None:
    """The reason compiling failed in this process, or None."""
    return _failed
