"""The tip references live in :mod:`cwbc.references` (below sim and hardware); this module
re-exports them under their former path."""

from ..references import *  # noqa: F401,F403
from ..references import __all__  # noqa: F401
