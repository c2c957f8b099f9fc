"""Per-pixel outcome of the solve: an enumeration with readable messages."""

from __future__ import annotations

import enum

import numpy as np


class Status(enum.IntEnum):
    """Why a pixel's solution is (or is not) trustworthy. Stored as ``int8`` maps.

    ``result.ok`` is ``status == CONVERGED``. Use ``Status(code).message`` for the text and
    [`status_counts`][jaxps.solver.status_counts] for a summary of a whole map.
    """

    CONVERGED = 0
    MAX_STEPS = 1
    TOO_FEW_LIGHTS = 2
    MASKED = 3
    SATURATED = 4
    INVALID_INPUT = 5
    AMBIGUOUS = 6
    NONFINITE = 7
    POOR_FIT = 8

    @property
    def message(self) -> str:
        return _MESSAGES[self]


_MESSAGES = {
    Status.CONVERGED: "converged: the fit is trustworthy",
    Status.MAX_STEPS: (
        "not converged within the iteration budget (raise max_steps, or the pixel sits near a "
        "degenerate configuration)"
    ),
    Status.TOO_FEW_LIGHTS: (
        "fewer than min_lights usable (lit, unsaturated) observations: the normal is not "
        "determined; add lights or lower shadow_threshold"
    ),
    Status.MASKED: "outside the mask: not solved",
    Status.SATURATED: (
        "too few usable observations once saturated ones are excluded (lower the exposure or "
        "raise saturation)"
    ),
    Status.INVALID_INPUT: "an observation is NaN, infinite or negative: not solved",
    Status.AMBIGUOUS: (
        "ambiguous: another normal (with another I_max) explains the intensities as well "
        "(Theorem 6.1), or the local Jacobian is singular; give imax to solve the normalized "
        "equation, or use a rig for which jaxps.uniqueness.theorem61 reports unique"
    ),
    Status.NONFINITE: "the solver produced a non-finite value",
    Status.POOR_FIT: (
        "converged, but the residual is far above what the noise explains (chi-square test, "
        "see jaxps.solver._noise): the map, the lights, imax or the data do not fit this "
        "pixel (clipped or shadowed observations, a wrong light, a local minimum); the "
        "normal is returned but not trustworthy. Try robust=True, saturation=, "
        "model_tolerance= (the misfit a calibration of real data leaves), or check the "
        "lights and the map"
    ),
}


def status_counts(status) -> dict[str, int]:
    """Count the pixels of each status: ``{"CONVERGED": 1234, ...}`` (only non-zero ones)."""
    s = np.asarray(status).ravel()
    out = {}
    for st in Status:
        c = int(np.sum(s == int(st)))
        if c:
            out[st.name] = c
    return out
