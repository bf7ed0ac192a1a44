"""The kernels of :mod:`dzc.extract` and :mod:`dzc.defects`: the ahead-of-time compiled ones when
they are built and current (:mod:`dzc._aot`), else numba's JIT dispatchers of
:mod:`dzc._extract_kernels` (numba is then imported on the first call only).  The constants of
the results (``COL_*``, ``STATUS_*``) come from :mod:`dzc._extract_consts`."""
from ._aot import kernels
from ._extract_consts import *  # noqa: F401,F403

#: the entry points called from Python (their helpers are compiled into them)
NAMES = ("background_grid", "detect", "saddle_dips", "measure", "redetect_masked", "gaussian_sharpness",
         "gaussian_sharpness_diag", "bkg_at_points", "gather_windows", "sharp_pixels", "outlier_pixels",
         "column_offsets", "row_offsets", "background_map", "fill_nan_background",
         "background_grid_update")

globals().update(kernels("dzc._extract_kernels", NAMES))
