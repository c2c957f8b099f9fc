r"""Solving images that do not fit in memory: a pixel *source* read in row bands and an
output *sink* written chunk by chunk.

[`jaxps.solve`][] normally takes the whole ``(K, H, W)`` stack as an array and returns
image-sized device arrays (~50 bytes per pixel for the eleven output maps, 1.25 GB at
5000²). With an `AbstractPixelSource` as ``images`` it reads only what each stage needs:

- the image-level statistics are computed **once, over the whole image**, exactly as for an
  array: the peak (shadow threshold, the ``saturation="auto"`` plateau test) by
  `jaxps.solver._observations.image_peak` on each band of `AbstractPixelSource.bands`,
  combined (the maximum of the bands' maxima, the count at it summed: equal, not
  approximately equal); the Immerkær noise estimate from the same rows
  (`jaxps.solver._noise.noise_rows`) that it reads from an array;
- each chunk's pixels are gathered by `AbstractPixelSource.gather`, so the chunks (their
  pixels, their size, hence the fit-based noise quantile of each chunk) are those of the
  in-memory solve.

With an `AbstractSink` as ``sink`` the per-chunk outputs go to `AbstractSink.write` (host
arrays, in pixel order) instead of image-sized device arrays, and ``solve`` returns
``None``. The two are independent: an array with a sink, or a source without one, work too.
So a banded solve is the in-memory solve, computed in another order of memory: its outputs
are equal bit for bit (``tests/test_outofcore.py``).
"""

from __future__ import annotations

import abc
from collections.abc import Iterator

import numpy as np

from ._observations import image_peak

__all__ = ["AbstractPixelSource", "AbstractSink", "source_peak", "merge_peak"]


class AbstractPixelSource(abc.ABC):
    """A ``(K, H, W)`` image stack that is read in pieces (e.g. from disk, row band by row
    band). Values are those the solver would get from the equivalent array: already
    scaled, linearised and converted to grey as required."""

    @property
    @abc.abstractmethod
    def shape(self) -> tuple[int, int, int]:
        """``(K, H, W)``."""

    @property
    @abc.abstractmethod
    def dtype(self) -> np.dtype:
        """The floating type of the values."""

    @property
    def ndim(self) -> int:
        return 3

    @abc.abstractmethod
    def bands(self) -> Iterator[np.ndarray]:
        """All rows, top to bottom, as consecutive ``(K, rows, W)`` arrays."""

    @abc.abstractmethod
    def take_rows(self, rows: np.ndarray, image: int) -> np.ndarray:
        """``(len(rows), W)``: the given rows (ascending, repeats allowed) of one image."""

    @abc.abstractmethod
    def gather(self, pixels: np.ndarray) -> np.ndarray:
        """``(K, len(pixels))``: the observations of the given flat (row-major) pixel
        indices, ascending."""


class AbstractSink(abc.ABC):
    """Receives the per-pixel outputs of a solve chunk by chunk, in ascending pixel order."""

    @abc.abstractmethod
    def write(self, pixels: np.ndarray, outputs: dict[str, np.ndarray]) -> None:
        """``pixels (m,)`` flat indices (ascending, continuing the previous call's);
        ``outputs`` the fields of `jaxps.solver._result.OUTPUT_FIELDS` (and ``inliers
        (m, K)`` with ``robust=True``) as host arrays of ``m`` rows. Pixels never
        written are not solved (``MASKED``, zero outputs)."""


def source_peak(source: AbstractPixelSource) -> tuple[float, int, int]:
    """`jaxps.solver._observations.image_peak` of the whole source, band by band: the
    maximum of the bands' peaks, the number of values equal to it (summed over the bands
    whose peak it is) and the number of valid values. Equal to ``image_peak`` of the
    equivalent array."""
    acc = (0.0, 0, 0)
    for band in source.bands():
        acc = merge_peak(acc, image_peak(np.asarray(band)))
    return acc


def merge_peak(acc, band):
    """Two ``image_peak`` triples ``(peak, n_at_peak, n_valid)`` of disjoint parts of an
    image as the triple of their union (``acc`` may start as ``(0.0, 0, 0)``)."""
    (peak, n_peak, n_valid), (p, c, v) = acc, band
    if p > peak:
        peak, n_peak = p, c
    elif p == peak:
        n_peak += c
    n_valid += v
    return peak, (n_peak if n_valid else 0), n_valid
