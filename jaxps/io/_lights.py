r"""Light files: JSON, CSV and the DiLiGenT text files.

Directions are in the viewer frame of SPEC §1 (``x`` right, ``y`` up, ``z`` towards the camera;
DiLiGenT's ``light_directions.txt`` already uses it), pointing from the surface **to** the light.
They may be stored un-normalised: every row is checked by `jaxps.lights.validate` with
``normalize=True`` (finite, non-zero, upper hemisphere ``z > 0``) and scaled to unit length.

Formats, chosen by the file name:

- **JSON** (``.json``): an object
  ``{"directions": [[x, y, z], ...], "intensities": [s, ...] or [[r, g, b], ...]}``;
  ``"intensities"`` is optional (one positive number per light, or one per light and channel);
  a ``"comment"`` string is allowed; any other key is an error (it catches typos). A bare list
  ``[[x, y, z], ...]`` is read as the directions.
- **CSV** (``.csv``): one light per row, ``x,y,z[,intensity...]`` — no intensity column, one
  (scalar) or ``C`` (per channel); an optional header row (any non-numeric first row) and
  ``#`` comments are skipped.
- **Text** (``.txt``): the same with whitespace separators, e.g. DiLiGenT's
  ``light_directions.txt`` (``K`` rows ``x y z``). For a file named ``light_directions.txt``
  the intensities come from a ``light_intensities.txt`` beside it when present (``K`` rows
  ``r g b``).
- A **directory**: its ``light_directions.txt`` (and ``light_intensities.txt``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .. import lights as _lights
from ._errors import DataError

__all__ = ["LightFile", "load_lights", "read_table", "check_directions", "check_intensities"]

_JSON_KEYS = {"directions", "intensities", "comment"}


class LightFile(NamedTuple):
    """What `load_lights` read."""

    #: ``(K, 3)`` float64 unit directions (SPEC frame, towards the lights)
    directions: np.ndarray
    #: ``(K,)`` or ``(K, C)`` float64 positive intensities, or ``None`` when the file has none
    intensities: np.ndarray | None
    #: the file the directions came from
    path: str


def read_table(path: str | os.PathLike, *, delimiter: str | None = None, header: bool = False):
    """Read a numeric table, one row per line (``#`` starts a comment, blank lines skipped).

    **Arguments:** ``delimiter`` ``","`` for CSV or ``None`` for whitespace; ``header`` allows a
    non-numeric first row, which is skipped.

    **Returns:** ``(N, M)`` float64 array.

    **Raises** `DataError` naming the file and the line for missing/unreadable files, text that
    is not a number, rows of different lengths and empty tables.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise DataError(path, "file not found", "check the path and the file name") from None
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(path, f"cannot read text file ({e})", "check the file") from None
    rows: list[list[float]] = []
    first_line = None
    for lineno, line in enumerate(text.splitlines(), start=1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        fields = [f.strip() for f in line.split(delimiter)]
        try:
            vals = [float(f) for f in fields]
        except ValueError:
            if header and not rows and first_line is None:
                first_line = lineno  # the header row
                continue
            bad = next(f for f in fields if not _is_float(f))
            raise DataError(
                path, f"line {lineno}: {bad!r} is not a number", "fix or remove that line"
            ) from None
        if rows and len(vals) != len(rows[0]):
            raise DataError(
                path,
                f"line {lineno} has {len(vals)} values, earlier rows have {len(rows[0])}",
                "give every row the same columns",
            )
        rows.append(vals)
    if not rows:
        raise DataError(path, "holds no numeric rows", "give one light per line")
    return np.asarray(rows, dtype=np.float64)


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def check_directions(directions, path) -> np.ndarray:
    """Validate light rows read from ``path`` (`jaxps.lights.validate`, ``normalize=True``).

    **Returns:** ``(K, 3)`` float64 unit vectors. **Raises** `DataError` naming ``path``.
    """
    a = np.asarray(directions, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise DataError(
            path,
            f"light directions have shape {a.shape}, expected K rows of 3 numbers x y z",
            "give one direction x y z per light",
        )
    try:
        _lights.validate(a, normalize=True, name="light directions")
    except ValueError as e:
        raise DataError(path, str(e), "fix or remove those rows") from None
    # validate computes in JAX's default precision; normalise again here in float64.
    return a / np.linalg.norm(a, axis=1, keepdims=True)


def check_intensities(intensities, k: int, path) -> np.ndarray:
    """Validate light intensities from ``path``: ``K`` positive finite rows.

    **Returns:** ``(K,)`` (one column) or ``(K, C)`` float64. **Raises** `DataError`.
    """
    a = np.asarray(intensities, dtype=np.float64)
    if a.ndim == 2 and a.shape[1] == 1:
        a = a[:, 0]
    if a.ndim not in (1, 2) or a.shape[0] != k:
        raise DataError(
            path,
            f"has {a.shape[0] if a.ndim else 0} light intensity rows for {k} light directions",
            "give one intensity (or one per colour channel) per light",
        )
    rows = np.where(~np.all(np.isfinite(a) & (a > 0), axis=tuple(range(1, a.ndim))))[0]
    if rows.size:
        raise DataError(
            path,
            f"light intensity rows {rows[:5].tolist()} are not positive finite numbers",
            "intensities must be > 0 (they divide the images)",
        )
    return a


def _load_json(path: Path) -> LightFile:
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DataError(path, "file not found", "check the path and the file name") from None
    except json.JSONDecodeError as e:
        raise DataError(
            path, f"invalid JSON at line {e.lineno} column {e.colno} ({e.msg})", "fix the syntax"
        ) from None
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(path, f"cannot read file ({e})", "check the file") from None
    if isinstance(obj, list):
        obj = {"directions": obj}
    if not isinstance(obj, dict) or "directions" not in obj:
        raise DataError(
            path,
            'JSON must be an object with a "directions" list (or a bare list of [x, y, z])',
            'write {"directions": [[x, y, z], ...], "intensities": [...]}',
        )
    unknown = sorted(set(obj) - _JSON_KEYS)
    if unknown:
        raise DataError(
            path,
            f"unknown JSON key(s) {unknown}",
            f"allowed keys are {sorted(_JSON_KEYS)}",
        )
    dirs = _as_float_array(obj["directions"], path, "directions")
    d = check_directions(dirs, path)
    inten = obj.get("intensities")
    if inten is not None:
        inten = check_intensities(_as_float_array(inten, path, "intensities"), len(d), path)
    return LightFile(d, inten, str(path))


def _as_float_array(value, path, key) -> np.ndarray:
    try:
        return np.asarray(value, dtype=np.float64)
    except (ValueError, TypeError):
        raise DataError(
            path, f'"{key}" is not a rectangular list of numbers', "give one row per light"
        ) from None


def _load_table(path: Path, delimiter) -> LightFile:
    t = read_table(path, delimiter=delimiter, header=True)
    if t.shape[1] < 3:
        raise DataError(
            path,
            f"rows have {t.shape[1]} values, expected x y z [intensity...]",
            "give one light per row: x, y, z and optionally its intensity",
        )
    d = check_directions(t[:, :3], path)
    inten = check_intensities(t[:, 3:], len(d), path) if t.shape[1] > 3 else None
    if inten is None and path.name == "light_directions.txt":
        sib = path.with_name("light_intensities.txt")
        if sib.exists():
            inten = check_intensities(read_table(sib), len(d), sib)
    return LightFile(d, inten, str(path))


def load_lights(path: str | os.PathLike) -> LightFile:
    """Load light directions (and intensities) from a JSON, CSV or text file, or a directory.

    See the module docstring for the formats. **Returns** a `LightFile` with ``(K, 3)`` unit
    directions and ``(K,)``/``(K, C)`` intensities or ``None``.

    **Raises** `DataError` naming the file: missing or unreadable file, bad syntax, rows that
    are not three numbers, NaN/inf, zero or lower-hemisphere directions, intensity rows that do
    not match the directions or are not positive.
    """
    path = Path(path)
    if path.is_dir():
        f = path / "light_directions.txt"
        if not f.exists():
            raise DataError(
                path, "has no light_directions.txt", "give a light file (.json, .csv or .txt)"
            )
        return _load_table(f, None)
    if not path.exists():
        raise DataError(path, "file not found", "check the path and the file name")
    ext = path.suffix.lower()
    if ext == ".json":
        return _load_json(path)
    if ext == ".csv":
        return _load_table(path, ",")
    if ext == ".txt":
        return _load_table(path, None)
    raise DataError(
        path, f"unknown light file type {ext or '(none)'!r}", "use .json, .csv or .txt"
    )
