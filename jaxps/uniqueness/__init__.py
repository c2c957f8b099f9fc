r"""Uniqueness and completeness of photometric stereo for a rig and a reflectance map
(Tagare & deFigueiredo 1991, §V–VII; SPEC §4, §5, §7).

"With these lights and this material, is my reconstruction unique?" Four questions, each
answer saying whether it is a **proof** or **numerical evidence**:

- $(I_{\max}, n)$ unique with three lights (Theorem 6.1, eq. 44): [`theorem61`][]. A proof
  up to the sampling of $A$, given normalized uniqueness; a witness is a certificate.
- $(I_{\max}, n)$ unique with $K > 3$ lights: [`theorem61`][]. Local: rank of
  $[R, \partial_\theta R, \partial_\phi R]$; global: a search (numerical evidence).
- $n$ unique with $I_{\max}$ known (Theorems 5.1–5.3): [`normalized_uniqueness`][]. The
  theorems and the exact Lemma 5.3 cone test are proofs; the search is evidence.
- every visible normal lit by $k$ lights (Theorem 7.1): [`completeness`][]. Exact
  (arrangement of the terminator circles).

Pieces: [`jacobian_det`][] ($J$ of eq. 44 by autodiff in $(\theta, \phi)$, radians),
[`jacobian_det_pole_free`][] ($\tilde J = J/\sin\theta$), [`normalized_jacobian`][],
[`local_conditioning`][] (normalised $\sigma_{\min}$ for $K$ lights), [`find_witness`][]
(pairs with $R(n_2) = \beta R(n_1)$, float64, refined to rounding level),
[`normalized_uniqueness_sweep`][] (the $\phi$ range of the standard rig), [`optimal_rig`][]
(the $2k$-light ring of Theorem 7.1), [`uniqueness_margin`][], [`optimize_rig`][] and
[`minimal_unique_rig`][] (gradient-based rig design with optax, certified by
[`theorem61`][]) and [`plot_jacobian`][] (the paper's Fig. 16 for any rig).

Conventions: normals and lights in the viewer frame of [`jaxps.geometry`][]; arguments
``theta``, ``phi``, ``azimuth`` in **radians**, arguments ``*_deg`` in degrees; report fields
ending in ``_deg`` are degrees. The lit region is
$A = \{n : n_z > 0,\ i_l^\top n > 0\ \forall l\}$. Grids run in the dtype of the lights
(float32 by default, float64 under ``jax.enable_x64``); witnesses are always refined in
float64.

Results for the paper's case (SPEC §6; tests in ``tests/test_uniqueness.py``): eq. (12) with
lights at zenith 25°, azimuths 0, ±120° is **not** unique ($J \in [-0.046, 1.64]$ on $A$); on
azimuth 0 the normal of zenith 50° pairs with zenith 20.8403°, $\beta = 2.67487$. The
normalized equation for that rig is unique for every swept $\phi \in [5°, 175°]$, while the
theorems' reach is $\phi > 61.613°$ ((30), equal to the exact Lemma 5.3 cone test) and the
paper claims $\phi \ge 60°$: see [`jaxps.uniqueness._normalized`]. The optimiser turns the
25° rig into three lights at zenith ≈ 42.6° (azimuths 0, ±120°), certified unique.
"""

from ._completeness import CompletenessReport as CompletenessReport
from ._completeness import Theorem71Check as Theorem71Check
from ._completeness import completeness as completeness
from ._completeness import illumination_count as illumination_count
from ._completeness import optimal_rig as optimal_rig
from ._completeness import theorem71_conditions as theorem71_conditions
from ._jacobian import intensity_vector as intensity_vector
from ._jacobian import jacobian_det as jacobian_det
from ._jacobian import jacobian_det_pole_free as jacobian_det_pole_free
from ._jacobian import jacobian_matrix as jacobian_matrix
from ._jacobian import local_conditioning as local_conditioning
from ._jacobian import normalized_jacobian as normalized_jacobian
from ._normalized import NormalizedReport as NormalizedReport
from ._normalized import NormalizedSweep as NormalizedSweep
from ._normalized import StandardRig as StandardRig
from ._normalized import lemma53_cone as lemma53_cone
from ._normalized import normalized_uniqueness as normalized_uniqueness
from ._normalized import normalized_uniqueness_sweep as normalized_uniqueness_sweep
from ._normalized import principal_triplets as principal_triplets
from ._normalized import standard_rig as standard_rig
from ._optimize import OptimizedRig as OptimizedRig
from ._optimize import minimal_unique_rig as minimal_unique_rig
from ._optimize import optimize_rig as optimize_rig
from ._optimize import uniqueness_margin as uniqueness_margin
from ._search import SearchResult as SearchResult
from ._search import Witness as Witness
from ._search import find_witness as find_witness
from ._theorem61 import Theorem61Report as Theorem61Report
from ._theorem61 import theorem61 as theorem61
from ._plot import plot_jacobian as plot_jacobian
