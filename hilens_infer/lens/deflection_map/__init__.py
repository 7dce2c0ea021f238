"""HFF deflection maps: read, interpolate (JAX), check the footprint, and export any lens model.

The Hubble Frontier Fields lens-model release (``hlsp_frontier_model_<cluster>_<team>_<version>_<product>.fits``,
see ``shared/data/README.md``) stores each model as a pair of FITS images of the deflection.

Conventions (established here; binding for this package)
-------------------------------------------------------
File side (the HFF convention):

* ``x-arcsec-deflect`` / ``y-arcsec-deflect``: the deflection alpha_hat in arcsec, scaled to
  D_LS/D_S = 1, decomposed along the map's **pixel axes**: x along FITS axis 1 (numpy column
  index ``i``), y along FITS axis 2 (numpy row index ``j``). On a North-up map (CDELT1 < 0) +x
  points towards decreasing RA, i.e. **West**, and +y North.
* ``x-pixels-deflect`` / ``y-pixels-deflect``: the same vector in pixels of that map
  (alpha_arcsec_k = alpha_pix_k * s_k, with s_k the pixel scale along axis k).
* Lens equation in the map's own pixel coordinates: the source of the image pixel position
  (i, j) lies at (i - alpha_pix_x, j - alpha_pix_y) (source = image - deflection, D_LS/D_S = 1).

Internal side (docs/architecture.md): offsets x East, y North (arcsec) in the gnomonic (TAN)
tangent plane of the lens model's :class:`~hilens_infer.sky.SkyFrame`; deflections (East, North),
arcsec, D_LS/D_S = 1.

Conversion. Let J = d(x_east, y_north)/d(i, j) be the Jacobian (arcsec per pixel) of the map's
pixel grid in the frame, evaluated at the map centre, with columns J_k (the on-sky step of one
pixel along axis k) and s_k = |J_k|. Then

    alpha_frame = J @ alpha_pix = sum_k alpha_arcsec_k * J_k / s_k .

For a North-up map with pixel p arcsec, J = diag(-p, +p): **alpha_east = -alpha_x_arcsec =
-alpha_pix_x * p, alpha_north = +alpha_y_arcsec = +alpha_pix_y * p**. For a map rotated by a CD/PC
matrix the columns of J rotate with it. When the frame's tangent point is the map's CRVAL (the
default) and the map is TAN without distortion, pixel -> frame offsets is exactly linear and J is
exact everywhere. For a frame with another tangent point (separated by d from CRVAL), the local
Jacobian at radius r from the map centre differs from the central one by ~ d r / R^2 (relative,
R = 206265 arcsec/rad), so the vector error is ~ |alpha| d r / R^2: 4e-5 arcsec for
|alpha| = 50", d = 100", r = 300". Deflections are converted once, at load time.

Layout (one concept per submodule; lower layers never import higher ones):

* ``kernels``: pure JAX interpolation kernels (bilinear, Keys bicubic) and the ``jnp`` homography.
* ``geometry``: the map WCS in a frame: frame -> pixel homography, central Jacobian, footprint box.
* ``model``: :class:`DeflectionMapLens` (JAX pytree, ``LensModel``) and :class:`MapInfo`.
* ``read``: FITS reading and validation, x/y pairing and globbing (:func:`read_hff_maps`,
  :func:`find_hff_pair`, :func:`open_hff_lens`).
* ``effective``: :class:`EffectiveDeflectionLens`, the effective map of a multi-plane model.
* ``export``: :func:`write_hff_maps`, :func:`export_lens_maps` and :func:`hff_filename` for any lens model.

This ``__init__`` only re-exports the public names; submodules import each other directly.
"""
from .effective import EffectiveDeflectionLens
from .export import DEFLECTION_PRODUCTS, DERIVED_PRODUCTS, export_lens_maps, hff_filename, write_hff_maps
from .model import DeflectionMapLens, MapInfo
from .read import find_hff_pair, open_hff_lens, read_hff_maps

__all__ = [
    "DeflectionMapLens",
    "MapInfo",
    "read_hff_maps",
    "open_hff_lens",
    "find_hff_pair",
    "write_hff_maps",
    "export_lens_maps",
    "hff_filename",
    "EffectiveDeflectionLens",
    "DEFLECTION_PRODUCTS",
    "DERIVED_PRODUCTS",
]
