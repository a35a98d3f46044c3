"""Values read from an upload's JSON documents, bounded before use: the document's size and
nesting, integers of any length, floats that overflow, and every number's range (issue 13: no
input may answer anything but a :class:`CaptureError` naming the field)."""

from __future__ import annotations

import json
import math
from typing import Any

from prose.io.capture.model import CaptureError

#: Largest magnitude of any number in transforms.json; anything larger is no camera quantity
#: (and a Python integer this large still converts to a float exactly enough to compare).
_MAX_MAGNITUDE = 1e12


def _parse_json(raw: bytes, where: str) -> Any:
    """``json.loads`` whose every failure is a :class:`CaptureError` naming ``where``."""
    try:
        return json.loads(raw)
    except json.JSONDecodeError as exc:
        raise CaptureError(f"{where}: not valid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})") from None
    except UnicodeDecodeError:
        raise CaptureError(f"{where}: not valid JSON (not UTF-8 text)") from None
    except RecursionError:
        raise CaptureError(f"{where}: not valid JSON (nested too deeply)") from None
    except ValueError as exc:  # Python's limit on the digits of an integer (int_max_str_digits)
        raise CaptureError(f"{where}: not valid JSON (a number too long to read: {exc})") from None


def _json_type(value: Any) -> str:
    """JSON's name for the type of a parsed value (for messages)."""
    names = {dict: "object", list: "array", str: "string", bool: "boolean", type(None): "null"}
    return names.get(type(value), "number" if isinstance(value, (int, float)) else type(value).__name__)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _number(
    value: Any,
    what: str,
    positive: bool = False,
    low: float = -_MAX_MAGNITUDE,
    high: float = _MAX_MAGNITUDE,
) -> float:
    """``value`` as a finite float in [low, high] (and > 0 when ``positive``); CaptureError naming
    ``what`` otherwise. Integers are compared before conversion, so a 400-digit one cannot overflow."""
    if not _is_number(value):
        raise CaptureError(f"{what} must be a number, not {_json_type(value)}")
    if isinstance(value, float) and not math.isfinite(value):
        raise CaptureError(f"{what} is not finite ({value})")
    if positive and value <= 0:
        raise CaptureError(f"{what} must be positive, got {_shown(value)}")
    if not low <= value <= high:
        raise CaptureError(f"{what} = {_shown(value)} is out of range; accepted: {_shown(low)} to {_shown(high)}")
    return float(value)


def _whole(value: Any, what: str, high: int) -> int:
    """A positive whole number at most ``high`` (pixel counts)."""
    if not _is_number(value) or (isinstance(value, float) and not (math.isfinite(value) and value.is_integer())):
        raise CaptureError(f"{what} must be a positive whole number, not {_shown(value)}")
    if not 0 < value <= high:
        raise CaptureError(f"{what} must be a positive whole number at most {high}, not {_shown(value)}")
    return int(value)


def _shown(value: Any) -> str:
    """A value for a message, at most 40 characters (a 4000-digit integer is not echoed whole)."""
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 10**15:
        return f"a {len(str(abs(value)))}-digit integer"
    text = f"{value:g}" if isinstance(value, float) else repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _flag(doc: dict[str, Any], key: str, where: str, default: bool) -> bool:
    value = doc.get(key, default)
    if not isinstance(value, bool):
        raise CaptureError(f"{where}: {key} must be true or false, not {_json_type(value)}")
    return value
