"""The emulator's JSON file format ``hilens-emulator`` v1: its name and version, the keys a file may hold, the
checksum of its content (:func:`checksum`), and :func:`jsonable` for provenance and fit records. The reader and
writer are :meth:`Emulator.load <hilens_infer.emulator.model.Emulator.load>` /
:func:`~hilens_infer.emulator.model.load_emulator` and :meth:`Emulator.save <hilens_infer.emulator.model.Emulator.save>`.
"""
from __future__ import annotations

import hashlib
import json

import numpy as np

FORMAT_NAME = "hilens-emulator"
FORMAT_VERSION = 1

#: the keys of an emulator file and of its "model" object (anything else is an error)
TOP_KEYS = {"format", "format_version", "hilens_version", "model", "provenance", "fit", "checksum"}
MODEL_KEYS = {"kind", "degree", "knots", "mhi_range", "y_loc", "y_scale", "sd_floor_dex", "coef_logit",
              "coef_mean", "coef_logsd"}


def checksum(d: dict) -> str:
    """SHA-256 of the file's content without its checksum (canonical JSON: sorted keys; floats as repr,
    which JSON round-trips exactly)."""
    body = {k: v for k, v in d.items() if k != "checksum"}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return "sha256:" + hashlib.sha256(text.encode()).hexdigest()


def jsonable(obj):
    """``obj`` with NumPy scalars and arrays made plain Python, and anything else not JSON-native made a string
    (dict keys included): what the emulator file and the validation summary store."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    return str(obj)
