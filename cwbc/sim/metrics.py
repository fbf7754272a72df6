"""Moved to :mod:`cwbc.metrics`; kept importable for code that still imports it from here."""

from ..metrics import *  # noqa: F401,F403
from ..metrics import __all__  # noqa: F401
