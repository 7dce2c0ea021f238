"""Lenstool models (package being assembled from the former ``lens/lenstool.py``)."""
from .model import *  # noqa: F401,F403
from .model import __all__  # noqa: F401
