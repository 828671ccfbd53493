"""Packaged parameter sets (one TOML file per sub-model) and their validated loader."""

from .loader import Param, ParamSet, load_params, parse_overrides

__all__ = ["Param", "ParamSet", "load_params", "parse_overrides"]
