r"""Reading real data and writing results (the real-data workflow).

- **Images**: `load_images` (PNG 8/16-bit exact — including 16-bit RGB, which Pillow would
  reduce to 8 bits —, TIFF, ``.npy``), scaled to ``[0, 1]`` by the format's full range.
- **Larger than memory**: `open_stack` → `BandedStack`, the stack of `load_images` read
  by row bands (``jaxps solve`` uses it when the images would not fit, see
  ``jaxps._outofcore``).
- **Lights**: `load_lights` (JSON, CSV, DiLiGenT text files).
- **Radiometry**: `linearize` (gamma or inverse response curve), `divide_intensities`,
  colour: `to_grey` and `channel_albedo` (per-channel albedo, one normal).
- **DiLiGenT layout**: `load_diligent` → `Dataset` (with the camera of ``K.txt`` when there
  is one, `read_intrinsics`), and `write_diligent`.
- **Results**: `write_results` into an all-or-nothing `OutputDir` (refuses to overwrite
  without ``overwrite=True``, the CLI's ``--force``), `angular_error_stats`.

Every problem with a data file raises `DataError` (a ``ValueError``) whose message is one line
naming the file, what is wrong and how to fix it. PNG and TIFF files are read by `imagecodecs`
and `tifffile` (core dependencies); scipy, for DiLiGenT's ``.mat`` files, is optional
(``jaxps[io]``). Each is imported only when a file needs it.
"""

from ._bands import BandedStack as BandedStack
from ._bands import open_stack as open_stack
from ._diligent import Dataset as Dataset
from ._diligent import load_diligent as load_diligent
from ._diligent import read_intrinsics as read_intrinsics
from ._diligent import write_diligent as write_diligent
from ._errors import DataError as DataError
from ._errors import OutputRefusedError as OutputRefusedError
from ._images import IMAGE_EXTENSIONS as IMAGE_EXTENSIONS
from ._images import MixedFormatWarning as MixedFormatWarning
from ._images import channel_albedo as channel_albedo
from ._images import load_images as load_images
from ._images import read_image as read_image
from ._images import to_grey as to_grey
from ._lights import LightFile as LightFile
from ._lights import load_lights as load_lights
from ._linearize import divide_intensities as divide_intensities
from ._linearize import linearize as linearize
from ._linearize import load_response as load_response
from ._maps import decode_normal_map as decode_normal_map
from ._maps import encode_normal_map as encode_normal_map
from ._writers import OutputDir as OutputDir
from ._writers import angular_error_stats as angular_error_stats
from ._writers import atomic_write_bytes as atomic_write_bytes
from ._writers import check_not_input as check_not_input
from ._writers import check_output_dir as check_output_dir
from ._writers import write_results as write_results

__all__ = [
    "BandedStack",
    "DataError",
    "Dataset",
    "IMAGE_EXTENSIONS",
    "LightFile",
    "OutputDir",
    "OutputRefusedError",
    "angular_error_stats",
    "atomic_write_bytes",
    "channel_albedo",
    "check_not_input",
    "check_output_dir",
    "decode_normal_map",
    "divide_intensities",
    "encode_normal_map",
    "linearize",
    "load_diligent",
    "load_images",
    "load_lights",
    "load_response",
    "open_stack",
    "read_image",
    "read_intrinsics",
    "to_grey",
    "write_diligent",
    "write_results",
]
