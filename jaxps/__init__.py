r"""jaxps: differentiable JAX photometric stereo for non-Lambertian (m-lobed) surfaces.

Implements Tagare & deFigueiredo, "A theory of photometric stereo for a class of diffuse
non-Lambertian surfaces", IEEE TPAMI 13(2), 1991: reflectance maps, rendering, the per-pixel
solve for the normal and $I_{\max}$, uniqueness analysis, normal integration and fitting.
Conventions: SPEC §1 — x right (columns), y up (against rows), z to the camera, view (0,0,1).
"""

from . import geometry as geometry
from . import lights as lights
from . import reflectance as reflectance
from ._heap import release_freed_memory as release_freed_memory
from ._render import cast_shadows as cast_shadows
from ._render import render as render
from .camera import Camera as Camera
from . import distributed as distributed
from . import colour as colour
from . import fit as fit
from . import integrate as integrate
from . import io as io
from . import solver as solver
from . import surfaces as surfaces
from . import uniqueness as uniqueness
from .solver import LambertianResult as LambertianResult
from .solver import SolveResult as SolveResult
from .solver import Status as Status
from .solver import enable_compilation_cache as enable_compilation_cache
from .solver import lambertian_ls as lambertian_ls
from .solver import solve as solve
from .solver import solve_models as solve_models

__version__ = "0.1.0"
