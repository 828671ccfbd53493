"""Uncertainty quantification on ensemble stores (Sobol' sensitivity, surrogates)."""
