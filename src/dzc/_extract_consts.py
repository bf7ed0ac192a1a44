"""The constants of the extraction kernels' results (no numba: importable by :mod:`dzc._kernels`
without loading the JIT kernels of :mod:`dzc._extract_kernels`)."""

# --------------------------------------------------------------------------------------------
# the columns of :func:`measure`'s result (one row per candidate; float64, NaN = not measured)
# --------------------------------------------------------------------------------------------
COL_X = 0                  # centroid column (px, origin 0)
COL_Y = 1                  # centroid row
COL_SIGMA_X = 2            # 1-sigma uncertainty of x (px)
COL_SIGMA_Y = 3            # 1-sigma uncertainty of y
COL_FLUX = 4               # flux above the background (ADU)
COL_PEAK = 5               # brightest usable pixel of the 3 x 3 around the candidate, above the background
COL_SIGMA = 6              # sigma of the Gaussian (px)
COL_SNR = 7                # flux / sigma(flux), width free
COL_NPIX = 8               # pixels of the window more than 3 rms above the background
COL_STATUS = 9             # STATUS_*
COL_SHARP = 10             # sharpness of the peak pixel (1 - mean of two neighbours / peak; 1: a hot pixel)
COL_NSAT = 11              # saturated pixels of the star's own core
COL_FLAGS = 12             # bit flags: MEASURE_EDGE
COL_SNR_FIXED_WIDTH = 13   # SNR of the flux with the width fixed at the fitted one (the CRB's); NaN unless STATUS_FIT
N_COLUMNS = 14

STATUS_FIT = 0             # Gaussian fit
STATUS_MOMENTS = 1         # windowed Gaussian moments (the fit failed)
STATUS_SATURATED = 2       # centre of the saturated core
STATUS_FAILED = 3          # not measured

MEASURE_EDGE = 1           # COL_FLAGS bit: within edge_px of the frame edge, or NaN pixels near the centre
