"""1D-0D arterial network (heart to the PICA-like branches), batched in torch; cm, g, s inside.

Public API: :func:`simulate` (periodic beat, Q0 of vessel 37 and its waveform), :func:`load_network`,
:func:`calibrate_windkessels`.
"""

from .network import Network, load_network
from .solver import ArterialModel, ArterialResult, simulate

__all__ = ["ArterialModel", "ArterialResult", "Network", "load_network", "simulate"]
