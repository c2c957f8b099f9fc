"""The per-pixel photometric-stereo solver: [`solve`][jaxps.solve], Lambertian least
squares, statuses and the result object."""

from ._lambertian import LambertianResult as LambertianResult
from ._lambertian import lambertian_ls as lambertian_ls
from ._solve import SolveResult as SolveResult
from ._solve import solve as solve
from ._status import Status as Status
from ._status import status_counts as status_counts
