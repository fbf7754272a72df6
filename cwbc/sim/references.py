"""The tip references live in :mod:`cwbc.references` (below sim and hardware); this module
re-exports them under their former path."""

from ..references import (
    DEFAULT_DURATION,
    PARAM_RANGES,
    TIMING,
    TRACKING_KINDS,
    AnalyticReference,
    ReachabilityReport,
    Reference,
    SampledReference,
    check_reachability,
    load_csv_reference,
    make_reference,
    sample_params,
)

__all__ = [
    "TRACKING_KINDS",
    "DEFAULT_DURATION",
    "PARAM_RANGES",
    "TIMING",
    "Reference",
    "AnalyticReference",
    "SampledReference",
    "make_reference",
    "sample_params",
    "load_csv_reference",
    "ReachabilityReport",
    "check_reachability",
]
