"""The solver's options: one object, validated once, with every dtype-dependent default
computed here (`SolverOptions.resolve`)."""

from __future__ import annotations

import dataclasses
import math

from ._start import INIT_MODES

__all__ = ["SolverOptions", "BACKENDS", "LOSSES"]

BACKENDS = ("fused", "optimistix", "jaxopt")
LOSSES = ("l2", "huber", "cauchy")


@dataclasses.dataclass(frozen=True)
class SolverOptions:
    """Everything about a solve that is fixed at compile time (hashable: a static argument
    of the compiled calls). The iteration counts are *not* here: they are traced, so that
    changing them does not recompile. Field meanings: see [`jaxps.solve`][]."""

    backend: str = "fused"
    multistart: bool | str = True
    init: str = "auto"
    max_rotation: float = 0.2
    xtol: float = 1e-4
    xtol_std: float = 0.05
    noise_std: float | None = None
    ambiguity_angle_deg: float = 2.0
    ambiguity_rtol: float = 1e-3
    identifiability_tol: float = 1e-3
    loss: str = "l2"
    robust_scale: float | None = None
    irls_passes: int = 3
    robust: bool = False
    robust_threshold: float = 3.0
    robust_passes: int = 8
    robust_scale_from: str = "inliers"
    restart_min_angle_deg: float = 8.0
    refine: bool = True
    differentiable: bool = False
    library_max_steps: int = 100
    library_rtol: float = 1e-5
    library_atol: float = 1e-6
    library_tol: float = 1e-5

    @property
    def fused(self) -> bool:
        return self.backend == "fused"

    @staticmethod
    def default_max_steps(backend: str, f64: bool) -> int:
        """LM iterations of the first pass: fused 12 (float32) / 20 (float64); library
        backends 100."""
        return (20 if f64 else 12) if backend == "fused" else 100

    @classmethod
    def resolve(
        cls,
        *,
        f64: bool,
        backend: str = "fused",
        multistart=True,
        init: str = "auto",
        max_rotation: float = 0.2,
        xtol: float | None = None,
        xtol_std: float | None = None,
        noise_std: float | None = None,
        ambiguity_angle_deg: float = 2.0,
        ambiguity_rtol: float = 1e-3,
        identifiability_tol: float = 1e-3,
        loss: str = "l2",
        robust_scale: float | None = None,
        robust: bool = False,
        robust_threshold: float = 3.0,
        robust_passes: int = 8,
        robust_scale_from: str = "inliers",
        refine: bool = True,
        differentiable: bool = False,
        max_steps: int = 100,
    ) -> SolverOptions:
        """Validate the user's options and fill in the defaults for the dtype (``f64``:
        float64). **Raises** ``ValueError`` naming the option and the allowed values."""
        if backend not in BACKENDS:
            raise ValueError(f"solve: backend must be one of {BACKENDS}, got {backend!r}")
        if backend == "jaxopt":  # an optional dependency: fail here, before any work
            from ._backends import import_jaxopt

            import_jaxopt()
        if loss not in LOSSES:
            raise ValueError(f"solve: loss must be 'l2', 'huber' or 'cauchy', got {loss!r}")
        if init not in INIT_MODES:
            raise ValueError(f"solve: init must be one of {INIT_MODES}, got {init!r}")
        if not isinstance(robust, bool):
            raise ValueError(f"solve: robust must be True or False, got {robust!r}")
        if isinstance(robust_passes, bool) or not isinstance(robust_passes, int) \
                or robust_passes < 1:
            raise ValueError(f"solve: robust_passes must be an integer >= 1, got "
                             f"{robust_passes!r}")
        if robust_scale_from not in ("inliers", "usable"):
            raise ValueError("solve: robust_scale_from must be 'inliers' or 'usable', got "
                             f"{robust_scale_from!r}")
        if _positive("robust_threshold", robust_threshold) < 1.0:
            raise ValueError("solve: robust_threshold (robust standard deviations) must be "
                             f">= 1, got {robust_threshold!r}")
        return cls(
            backend=backend,
            multistart=_multistart_mode(multistart),
            init=init,
            max_rotation=_positive("max_rotation", max_rotation),
            xtol=_positive("xtol", xtol if xtol is not None else (1e-10 if f64 else 1e-4)),
            xtol_std=_non_negative(
                "xtol_std", xtol_std if xtol_std is not None else (0.0 if f64 else 0.05)
            ),
            noise_std=None if noise_std is None else _positive("noise_std", noise_std),
            ambiguity_angle_deg=_non_negative("ambiguity_angle_deg", ambiguity_angle_deg),
            ambiguity_rtol=_non_negative("ambiguity_rtol", ambiguity_rtol),
            identifiability_tol=_non_negative("identifiability_tol", identifiability_tol),
            loss=loss,
            robust_scale=None if robust_scale is None else _positive("robust_scale", robust_scale),
            robust=robust,
            robust_threshold=float(robust_threshold),
            robust_passes=int(robust_passes),
            robust_scale_from=robust_scale_from,
            refine=bool(refine),
            differentiable=bool(differentiable),
            library_max_steps=int(max_steps) if backend != "fused" else 0,
            library_rtol=1e-8 if f64 else 1e-5,
            library_atol=1e-10 if f64 else 1e-6,
            library_tol=1e-12 if f64 else 1e-5,
        )


def model_tolerance(v) -> float:
    """The validated ``model_tolerance`` of [`jaxps.solve`][] (a traced value of the compiled
    solver, not an option: a new value does not recompile). **Raises** ``ValueError``
    unless ``0 <= v < 1``."""
    f = _non_negative("model_tolerance", v)
    if f >= 1.0:
        raise ValueError("solve: model_tolerance (a relative misfit, e.g. 0.01) must be < 1, "
                         f"got {v!r}")
    return f


def _number(name, v) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"solve: {name} must be a number, got {v!r}") from None
    if not math.isfinite(f):
        raise ValueError(f"solve: {name} must be finite, got {v!r}")
    return f


def _positive(name, v) -> float:
    f = _number(name, v)
    if f <= 0:
        raise ValueError(f"solve: {name} must be > 0, got {v!r}")
    return f


def _non_negative(name, v) -> float:
    f = _number(name, v)
    if f < 0:
        raise ValueError(f"solve: {name} must be >= 0, got {v!r}")
    return f


def _multistart_mode(m):
    if m is True or m == "auto":
        return True
    if m is False or m is None or m == "off":
        return False
    if m == "all":
        return "all"
    raise ValueError(f"solve: multistart must be True/'auto', 'all' or False, got {m!r}")
