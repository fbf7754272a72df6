"""A simulated monocular (learned, single-image) depth estimate of the tip camera's frames
(:class:`MonocularDepth`, one :class:`MonocularDepthSequence` per video).

Monocular depth model
---------------------
:class:`MonocularDepth` imitates a learned single-image depth network: its output is right
only up to an unknown global scale.  A :meth:`~MonocularDepth.sequence` (one per video / trial)
draws ``log(scale)`` uniformly in ``log(scale_range)``; before every frame after the first the
log-scale takes a gaussian random-walk step of standard deviation ``scale_drift`` (reflected
at the ends of the range).  A frame's estimate is::

    estimate = scale * gaussian_filter(depth, blur_sigma_px) * exp(noise_rel * n)

with ``n`` unit-variance gaussian noise, white (``noise_corr_px = 0``) or smoothed by a gaussian of
``noise_corr_px`` pixels and rescaled back to unit variance (default 2 px: errors of learned
estimators are spatially correlated).  The median of ``estimate / depth`` is therefore the
hidden ``scale`` (for smooth depth), the relative noise about ``noise_rel``, and the estimate is
always positive and finite.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter

from ..._checks import bounded, validate_fields
from .render import DepthFrame

__all__ = ["MonocularDepth", "MonocularDepthSequence"]


@dataclass(frozen=True)
class MonocularDepth:
    """Simulated monocular (learned, single-image) depth estimate: right up to an unknown,
    slowly drifting global scale, blurred and noisy (see the module docstring).

    scale_range : (lo, hi), 0 < lo <= hi: the per-sequence scale is log-uniform in it.
    blur_sigma_px : gaussian blur of the depth, pixels, >= 0 (scipy.ndimage.gaussian_filter).
    noise_rel : relative (multiplicative, log-normal) noise, standard deviation, in [0, 1).
    noise_corr_px : correlation length of the noise, pixels, >= 0 (0 = white noise).
    scale_drift : standard deviation of the per-frame random-walk step of log(scale), in [0, 1).
    """

    scale_range: tuple[float, float] = (0.5, 2.0)
    blur_sigma_px: float = bounded(1.5, ge=0, le=1e3)
    noise_rel: float = bounded(0.05, ge=0, lt=1)
    noise_corr_px: float = bounded(2.0, ge=0, le=1e3)
    scale_drift: float = bounded(0.02, ge=0, lt=1)

    def __post_init__(self) -> None:
        validate_fields(self, "MonocularDepth.")
        sr = self.scale_range
        try:
            lo, hi = (float(v) for v in sr)
        except (TypeError, ValueError):
            raise ValueError(f"MonocularDepth.scale_range must be two numbers (lo, hi), got {sr!r}") from None
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
            raise ValueError(f"MonocularDepth.scale_range must be finite with 0 < lo <= hi, got {sr!r}")
        object.__setattr__(self, "scale_range", (lo, hi))

    def sequence(self, seed: int | np.random.Generator | np.random.SeedSequence) -> MonocularDepthSequence:
        """A new sequence (one video): draws its hidden scale from ``seed`` (an int >= 0, a
        ``numpy.random.SeedSequence`` or a ``Generator``, which is then used, not copied)."""
        if isinstance(seed, np.random.Generator):
            gen = seed
        elif isinstance(seed, np.random.SeedSequence):
            gen = np.random.default_rng(seed)
        elif isinstance(seed, (int, np.integer)) and not isinstance(seed, bool) and seed >= 0:
            gen = np.random.default_rng(int(seed))
        else:
            raise ValueError(f"seed must be an integer >= 0, a SeedSequence or a numpy Generator, got {seed!r}")
        return MonocularDepthSequence(self, gen)


class MonocularDepthSequence:
    """The state of one simulated monocular-depth video: its Generator and the current hidden
    ``scale`` (exposed for tests and diagnostics only: a navigator must not read it)."""

    def __init__(self, model: MonocularDepth, gen: np.random.Generator) -> None:
        self.model = model
        self._gen = gen
        lo, hi = model.scale_range
        self._llo, self._lhi = math.log(lo), math.log(hi)
        self._log_scale = float(gen.uniform(self._llo, self._lhi)) if hi > lo else self._llo
        self.frames = 0
        self._noise_norm: float | None = None

    @property
    def scale(self) -> float:
        """The scale used for the latest estimate (before the first: the one the first will use)."""
        return math.exp(self._log_scale)

    def _step_scale(self) -> None:
        m = self.model
        if m.scale_drift > 0:
            v = self._log_scale + float(self._gen.normal(0.0, m.scale_drift))
            span = self._lhi - self._llo
            if span <= 0:
                v = self._llo
            else:  # reflect into [lo, hi]
                v = (v - self._llo) % (2 * span)
                v = self._llo + (v if v <= span else 2 * span - v)
            self._log_scale = v

    def _smooth_noise(self, shape: tuple[int, int]) -> np.ndarray:
        n = self._gen.standard_normal(shape)
        s = self.model.noise_corr_px
        if s <= 0:
            return n
        if self._noise_norm is None:  # the exact std of filtered unit white noise (away from borders)
            size = 2 * int(math.ceil(4 * s)) + 1
            delta = np.zeros((size, size))
            delta[size // 2, size // 2] = 1.0
            k = gaussian_filter(delta, s, mode="constant")
            self._noise_norm = float(np.sqrt(np.sum(k * k)))
        smooth: np.ndarray = gaussian_filter(n, s, mode="reflect") / self._noise_norm
        return smooth

    def estimate(self, frame: DepthFrame) -> np.ndarray:
        """(H, W) estimated depth (positive, finite) of ``frame``; advances the sequence."""
        if not isinstance(frame, DepthFrame):
            raise ValueError(f"frame must be a DepthFrame, got {type(frame).__name__}")
        if self.frames > 0:
            self._step_scale()
        self.frames += 1
        m = self.model
        d = np.asarray(frame.depth, dtype=float)
        if m.blur_sigma_px > 0:
            d = gaussian_filter(d, m.blur_sigma_px, mode="nearest")
        est = self.scale * d
        if m.noise_rel > 0:
            est = est * np.exp(m.noise_rel * self._smooth_noise(d.shape))
        return np.maximum(est, np.finfo(float).tiny)
