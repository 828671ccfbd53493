"""Errors raised on bad input, before any work starts."""


class ConfigError(ValueError):
    """A configuration, parameter, file or command-line value that cannot be used.

    The message names the field (and the file where there is one), the value and what is allowed;
    the CLI prints it as one line and exits non-zero without writing anything.
    """


def check_range(flag: str, value, lo, hi, unit: str = ""):
    """``value`` if ``lo <= value <= hi`` (NaN fails), else ConfigError ``FLAG VALUE: allowed LO ... HI UNIT``."""
    if not lo <= value <= hi:
        raise ConfigError(f"{flag} {value:g}: allowed {lo:g} ... {hi:g}{' ' + unit if unit else ''}")
    return value
