"""Physical and unit constants used by more than one module, each defined once with its source."""
import math

#: arcsec per radian, 180 / pi * 3600 = 206264.806... (definition of the arcsecond)
ARCSEC_PER_RAD = 180.0 / math.pi * 3600.0
#: speed of light in vacuum, km/s (exact: the SI definition of the metre, 17th CGPM 1983; CODATA 2018)
C_KMS = 299792.458
#: speed of light in vacuum, m/s (exact, as :data:`C_KMS`)
C_MS = 299792458.0
#: rest frequency of the HI 21-cm hyperfine line, MHz (Hellwig et al. 1970, IEEE Trans. Instrum. Meas. IM-19, 200)
NU_HI_MHZ = 1420.405751768
#: constant of the optically thin HI flux-mass relation M_HI = 49.7 D_L^2 S_HI / mu [Msun, Mpc, Jy Hz]
#: (Meyer et al. 2017, PASA 34, e052, Eq. 50)
HI_MASS_CONST = 49.7
