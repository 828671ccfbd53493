"""1D-0D arterial network (heart to the PICA-like branches), batched in torch; cm, g, s inside.

Public API: :func:`simulate` (periodic beat; ``ArterialResult.q0_vessel37`` and ``.q0_waveform``,
Q at the outlet of vessel 37 over the last beat), :func:`load_network`, :func:`calibrate_windkessels`.
"""

from .calibration import calibrate_windkessels
from .network import Network, load_network
from .solver import ArterialModel, ArterialResult, simulate

__all__ = ["ArterialModel", "ArterialResult", "Network", "calibrate_windkessels", "load_network", "simulate"]
