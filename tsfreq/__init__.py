"""tsfreq: temporal sampling frequency as an explicit, reproducible training-set variable."""

__version__ = "0.2.0"
