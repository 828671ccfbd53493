"""Capillary network and tissue (3D-1D): network I/O, flow, coupling and oxygen transport."""

from .network import Network, read_network
from .synthetic import synthetic_network

__all__ = ["Network", "read_network", "synthetic_network"]
