"""scanfit: an animatable body model, correlated in identity and pose, learned from range scans.

Implements Allen, Curless, Popović & Hertzmann, "Learning a correlated model of identity and
pose-dependent body shape variation for real-time synthesis", SCA 2006.
"""
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("scanfit")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+source"
