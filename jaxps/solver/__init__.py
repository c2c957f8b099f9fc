"""The per-pixel photometric-stereo solver: [`solve`][jaxps.solve], Lambertian least
squares, statuses, the result object and the compilation cache.

Layout, by stage: ``_solve`` (entry point), ``_options`` (all options and dtype-dependent
defaults), ``_observations`` (the usable-observation rule), ``_problem`` (the per-pixel
problem and the batched `Problem` with its light blocks), ``_evaluate`` (cost and
Gauss–Newton sums), ``_lm`` (the LM loop and its state), ``_start`` (starting normals),
``_cascade`` (passes and compaction), ``_multistart`` (second starts, ambiguity),
``_uncertainty``, ``_implicit`` (gradients), ``_choose`` (per-pixel choice among maps:
`solve_models`), ``_core`` (the stages of one chunk),
``_dispatch`` (compilation, chunking, sharding, the persistent cache), ``_stream`` (pixel
sources read by row bands and output sinks: images larger than memory), ``_result``,
``_backends`` (optimistix / jaxopt); XLA:CPU workarounds live in ``jaxps._xla``.
"""

from ._choose import solve_models as solve_models
from ._dispatch import enable_compilation_cache as enable_compilation_cache
from ._lambertian import LambertianResult as LambertianResult
from ._lambertian import lambertian_ls as lambertian_ls
from ._result import SolveResult as SolveResult
from ._solve import solve as solve
from ._status import Status as Status
from ._status import status_counts as status_counts
