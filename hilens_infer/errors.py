"""Exception types shared across the package.

Every user-facing error names the parameter, file or line that is wrong and what was expected.
"""


class HilensError(Exception):
    """Base class for all hilens-infer errors."""


class InputError(HilensError, ValueError):
    """A parameter value is invalid (names the parameter and the expected range)."""


class FileFormatError(HilensError, ValueError):
    """A file could not be read: the message names the file, the line (when known) and what was expected."""

    def __init__(self, path, message, line=None):
        self.path = str(path)
        self.line = line
        where = f"{self.path}:{line}" if line is not None else self.path
        super().__init__(f"{where}: {message}")


class FootprintError(HilensError, ValueError):
    """Rays fall outside the region where a lens model (e.g. a deflection map) is defined."""


class HilensWarning(UserWarning):
    """Base class for all hilens-infer warnings (``warnings.simplefilter("error", HilensWarning)`` turns them all
    into errors)."""


class EmulatorWarning(HilensWarning):
    """The emulator is used or fitted in a way that may bias it (outside its range, odd design)."""


class ConvergenceWarning(HilensWarning):
    """NUTS did not converge well enough to trust the posterior (r_hat, ESS or divergences)."""


class FootprintWarning(HilensWarning):
    """The lens model's field cannot hold the largest disks of the prior: the prior was cut (see the message)."""


def read_text_lines(path) -> list[str]:
    """The lines of a text file (undecodable bytes replaced), or a FileFormatError naming the file."""
    p = str(path)
    try:
        with open(p, "r", encoding="utf-8", errors="replace") as fh:
            return fh.read().splitlines()
    except OSError as exc:
        raise FileFormatError(p, f"cannot read the file: {exc.strerror or exc}") from None


def _binary_kind(raw: bytes) -> str:
    """A phrase naming a known binary format from its first bytes ('' if none)."""
    if raw[:4] == b"\x89HDF":
        return "a netCDF-4/HDF5 file (a SimulationSet chunk, or a posterior)"
    if raw[:3] == b"CDF":
        return "a netCDF-3 file (a SimulationSet or a posterior)"
    if raw[:4] == b"PK\x03\x04":
        return "a zip archive (an .xlsx spreadsheet?)"
    if raw[:6] == b"SIMPLE":
        return "a FITS file"
    return ""


def read_text(path, expected: str) -> str:
    """The text of ``path``: UTF-8 (a leading byte-order mark, as spreadsheets write it, skipped) or UTF-16 with
    its byte-order mark. Anything else is a FileFormatError that says what the file looks like (a netCDF, a
    FITS file, a spreadsheet) and that ``expected`` (e.g. ``"an emulator JSON file"``) was expected."""
    p = str(path)
    try:
        with open(p, "rb") as fh:
            raw = fh.read()
    except OSError as exc:
        raise FileFormatError(p, f"cannot read the file: {exc.strerror or exc}") from None
    if raw[:2] in (b"\xff\xfe", b"\xfe\xff"):
        try:
            return raw.decode("utf-16")
        except UnicodeDecodeError as exc:
            raise FileFormatError(p, f"not valid UTF-16 text (byte {exc.start}) although it starts with a UTF-16 "
                                     f"byte-order mark; {expected} was expected") from None
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        what = _binary_kind(raw)
        raise FileFormatError(p, (f"this is {what}, not {expected}" if what else
                                  f"not a text file (byte {exc.start} is not UTF-8); {expected} was expected"))
