r"""Fitting reflectance maps (and lights) to data — the open problem of the paper's §IX.

Tagare & deFigueiredo end (§IX) with: "Our efforts at obtaining reflectance map parameters
along with surface normals show that the problem can become ill-posed and some initial
estimates of the parameters are needed." jaxps is differentiable, so this module attacks it:

- [`calibrate`][jaxps.fit.calibrate]: known normals (a calibration sphere) → the map's
  parameters and $I_{\max}$, by Levenberg–Marquardt on the intensity residual, with
  Gauss–Newton uncertainties;
- [`joint`][jaxps.fit.joint]: unknown normals → the map's parameters, with the per-pixel
  normals (and $I_{\max}$) solved by [`jaxps.solve`][] *inside* the loss (bilevel; the
  solver's solution is differentiated by the implicit function theorem), and a verdict on
  whether the problem is well posed (conditioning, multi-start, Theorem 6.1 ambiguity);
- [`calibrate_lights`][jaxps.fit.calibrate_lights]: light directions and relative intensities
  from a sphere, through the same machinery;
- [`compare_models`][jaxps.fit.compare_models]: several maps fitted to the same data, one
  table of residuals, AIC/BIC and reconstruction errors;
- [`auto_map`][jaxps.fit.auto_map]: the map of ``jaxps solve --map auto``, chosen among
  several lobe families by consensus (the most observations explained) and fitted robustly
  on a subsample, and
  [`auto_map_channels`][jaxps.fit.auto_map_channels]: one such map per colour channel.

Every fit returns a [`FitResult`][jaxps.fit.FitResult] with ``.rmap`` (a map like any other),
``.imax`` and ``.report`` (a [`FitReport`][jaxps.fit.FitReport]).
"""

from ._auto import AUTO_FAMILIES as AUTO_FAMILIES
from ._auto import AUTO_FTOL as AUTO_FTOL
from ._auto import AUTO_HOLD as AUTO_HOLD
from ._auto import AutoMap as AutoMap
from ._auto import ChannelMaps as ChannelMaps
from ._auto import auto_map as auto_map
from ._auto import auto_map_channels as auto_map_channels
from ._calibrate import calibrate as calibrate
from ._calibrate import calibration_loss as calibration_loss
from ._joint import FIT_ROBUST_OPTIONS as FIT_ROBUST_OPTIONS
from ._joint import bilevel_loss as bilevel_loss
from ._joint import joint as joint
from ._lights import calibrate_lights as calibrate_lights
from ._params import Packer as Packer
from ._report import FitReport as FitReport
from ._report import FitResult as FitResult
from ._report import ParamEstimate as ParamEstimate
from ._select import ModelComparison as ModelComparison
from ._select import compare_models as compare_models
