"""ngvu-torch: a batched PyTorch engine for the 3D-1D-0D neuro-glial-vascular unit model.

Hermann, Koppl, Wagner, Wohlmuth et al., "A 3D-1D-0D Multiscale Model of the Neuro-Glial-Vascular
Unit for Synaptic and Vascular Dynamics in the Dorsal Vagal Complex", arXiv:2504.02540.
"""

from importlib.metadata import PackageNotFoundError, version

from .errors import ConfigError
from .params import load_params

try:
    __version__ = version("ngvu-torch")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0+unknown"

__all__ = ["ConfigError", "load_params", "__version__"]
