r"""Depth from normals or gradients (SPEC §8): Frankot–Chellappa, DCT/Poisson, masked CG.

Conventions (SPEC §1, binding for every function here):

* Arrays are indexed ``[row, col]``; $x$ grows with the column, $y$ grows **up** (against the
  row index), $z$ points to the camera. Pixel centres sit at
  $x = (c - (W-1)/2)\,\Delta x$, $y = ((H-1)/2 - r)\,\Delta y$.
* $p = \partial z/\partial x = \frac{1}{\Delta x}\partial z/\partial c$ and
  $q = \partial z/\partial y = -\frac{1}{\Delta y}\partial z/\partial r$;
  $n = (-p, -q, 1)/\sqrt{1+p^2+q^2}$.
* Depth is recovered up to an additive constant; every integrator returns zero mean (over the
  image, or over the mask).

| function | domain | boundary | cost |
|---|---|---|---|
| [`frankot_chellappa`][jaxps.integrate.frankot_chellappa] | rectangle | periodic | 3 real FFTs |
| [`poisson_dct`][jaxps.integrate.poisson_dct] | rectangle | Neumann | 2 real FFTs |
| [`masked_poisson`][jaxps.integrate.masked_poisson] | any mask, weights | natural | PCG |

All are jit-compiled, work in float32 and float64, and are differentiable in their inputs.
"""

from ._dct import poisson_dct as poisson_dct
from ._fft import frankot_chellappa as frankot_chellappa
from ._fft import frankot_chellappa_normals as frankot_chellappa_normals
from ._helpers import depth_to_gradients as depth_to_gradients
from ._helpers import depth_to_normals as depth_to_normals
from ._helpers import normals_to_gradients as normals_to_gradients
from ._integrate import integrate as integrate
from ._masked import MaskedInfo as MaskedInfo
from ._masked import masked_poisson as masked_poisson
from ._mesh import write_mesh as write_mesh

__all__ = [
    "frankot_chellappa",
    "frankot_chellappa_normals",
    "poisson_dct",
    "masked_poisson",
    "MaskedInfo",
    "integrate",
    "normals_to_gradients",
    "depth_to_gradients",
    "depth_to_normals",
    "write_mesh",
]
