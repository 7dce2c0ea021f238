"""Load a lens model from what a user types: an analytic spec, a Lenstool .par file, or HFF maps.

``load_lens(spec, z_lens=None)`` accepts

* ``best.par`` or ``best.par#17`` (Lenstool model, optionally its MCMC realisation 17);
* ``X.fits,Y.fits`` (a pair of HFF deflection maps, ``x-``/``y-arcsec-deflect`` or ``-pixels-deflect``);
  ``z_lens`` is then required;
* an analytic spec such as ``sis:theta_e=30,ra=39.97,dec=-1.58`` (components joined with ``+``;
  see :func:`hilens_infer.lens.parametric.parse_lens_spec`);
* a lens descriptor ``NAME.toml`` (keys ``name``, ``z_lens``, ``spec``, optional ``team``,
  ``version``, ``description``), or the bare name of one in the repository's ``models/lenses/``
  (e.g. ``demo-cluster``).
"""
from __future__ import annotations

from pathlib import Path

from ..errors import FileFormatError, InputError
from ..schema import check_keys, check_type

#: built-in lens descriptors
REPO_LENSES = Path(__file__).resolve().parents[2] / "models" / "lenses"


#: the keys of a lens descriptor (anything else is an error naming the nearest one)
_DESCRIPTOR_KEYS = {"name", "z_lens", "spec", "team", "version", "description"}
_FITS_ENDINGS = (".fits", ".fits.gz", ".fit", ".fts")


def _single_map_error(spec: str, parts: list) -> InputError:
    """The error for a spec that names FITS files but not an x/y pair."""
    from .deflection_map.read import _y_twin

    given = [p for p in parts if p]
    hint = ""
    if len(given) == 1:
        twin = _y_twin(given[0])
        if twin != given[0] and Path(twin).is_file():
            hint = f" (e.g. --lens {given[0]},{twin})"
    return InputError(f"lens {spec!r}: HFF deflection maps come as a pair, the x map then the y map, separated by "
                      f"a comma: X.fits,Y.fits{hint}; got {len(given)} file(s)")


def builtin_lenses() -> list[str]:
    """Names of the lens descriptors shipped in ``models/lenses``."""
    return sorted(p.stem for p in REPO_LENSES.glob("*.toml")) if REPO_LENSES.is_dir() else []


def load_lens_descriptor(path, z_lens: float | None = None):
    """A ParametricLens from a TOML descriptor (see module docstring); errors name the file."""
    import tomllib

    from .parametric import parse_lens_spec

    path = Path(path)
    try:
        text = path.read_text()
        d = tomllib.loads(text)
    except FileNotFoundError:
        raise InputError(f"lens descriptor {path} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise FileFormatError(path, f"not valid TOML: {exc}") from None
    check_keys(path, None, d, _DESCRIPTOR_KEYS, text=text)
    for key in ("spec", "z_lens"):
        if key not in d:
            raise FileFormatError(path, f"missing key {key!r} (expected name, z_lens, spec)")
    check_type(path, None, "spec", d["spec"], (str,), "a string", text=text)
    check_type(path, None, "z_lens", d["z_lens"], (int, float), "a number", text=text)
    for key in ("name", "team", "version", "description"):
        if key in d:
            check_type(path, None, key, d[key], (str,), "a string", text=text)
    spec = "".join(str(d["spec"]).split())
    z = float(d["z_lens"]) if z_lens is None else float(z_lens)
    lens = parse_lens_spec(spec, z_lens=z, name=str(d.get("name", path.stem)))
    lens.meta.update({k: d[k] for k in ("team", "version", "description") if k in d})
    lens.meta["descriptor"] = str(path)
    return lens


def load_lens(spec: str, z_lens: float | None = None):
    """Return a LensModel for ``spec`` (see module docstring); errors name the spec and what was expected."""
    spec = spec.strip()
    if not spec:
        raise InputError("--lens is empty: expected an analytic spec, a .par file or X.fits,Y.fits")
    head = spec.split("#", 1)[0]
    if head.endswith(".toml") or spec in builtin_lenses():
        path = Path(spec) if head.endswith(".toml") else REPO_LENSES / f"{spec}.toml"
        return load_lens_descriptor(path, z_lens)
    if head.endswith(".par"):
        from .lenstool import load_lens_model

        model = load_lens_model(spec)
        if z_lens is not None and abs(float(z_lens) - model.z_lens) > 1e-6:
            raise InputError(f"--z-lens {z_lens} disagrees with the Lenstool model's z_lens = {model.z_lens}")
        return model
    parts = [p.strip() for p in spec.split(",")]
    is_fits = [p.lower().endswith(_FITS_ENDINGS) for p in parts]
    if any(is_fits) and not (len(parts) == 2 and all(is_fits)):
        raise _single_map_error(spec, parts)
    if len(parts) == 2 and all(is_fits):
        from .deflection_map import read_hff_maps

        if z_lens is None:
            raise InputError("--z-lens is required with HFF deflection maps (the FITS files do not carry it)")
        for p in parts:
            if not Path(p).exists():
                raise InputError(f"deflection map {p} does not exist")
        return read_hff_maps(parts[0], parts[1], z_lens=float(z_lens))
    from .parametric import parse_lens_spec

    return parse_lens_spec(spec, z_lens=z_lens)
