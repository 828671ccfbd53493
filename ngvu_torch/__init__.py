"""ngvu-torch: a batched PyTorch engine for the 3D-1D-0D neuro-glial-vascular unit model.

Hermann, Koppl, Wagner, Wohlmuth et al., "A 3D-1D-0D Multiscale Model of the Neuro-Glial-Vascular
Unit for Synaptic and Vascular Dynamics in the Dorsal Vagal Complex", arXiv:2504.02540.

The root API::

    simulate(model, *, preset, members, n_units | network, duration_s, ...) -> xarray.Dataset
    run_ensemble(load_spec(path_or_dict)) -> EnsembleSummary   (a zarr store)
    load_params(submodels, preset, overrides) -> ParamSet
    get_model(name) -> driver (init / advance / observe / status)
    Status: the per-member status codes (OK, NONFINITE, OUT_OF_RANGE, SOLVER_FAILURE, NO_POLE)
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("ngvu-torch")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0+unknown"

from .errors import ConfigError  # noqa: E402
from .ensemble.runner import run_ensemble  # noqa: E402
from .ensemble.spec import load_spec  # noqa: E402
from .integrate.status import Status  # noqa: E402
from .models import get_model  # noqa: E402
from .params import load_params  # noqa: E402
from .simulation import simulate  # noqa: E402

__all__ = ["simulate", "run_ensemble", "load_spec", "load_params", "get_model", "Status", "ConfigError",
           "__version__"]
