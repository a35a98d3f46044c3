"""The base of every configuration model, and the helpers that merge, validate and parse them."""

from __future__ import annotations

import hashlib
import json
from typing import Any

from pydantic import BaseModel, ConfigDict, ValidationError


class ConfigModel(BaseModel):
    # No NaN / infinity: every threshold and size is a finite number (``inf`` passes ``gt=0``).
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    def fingerprint(self) -> str:
        """Stable short hash of the configuration (for artifact reuse)."""
        blob = json.dumps(self.model_dump(mode="json"), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


class ConfigError(ValueError):
    """A configuration file or override that cannot be used."""


class MalformedDocument(ConfigError):
    """A JSON document that is not one, or lies beyond the bounds of :func:`json_object`."""


#: Bounds of a JSON document read from outside (a request's options, ``--options``): nesting
#: depth, and the size of its numbers. A configuration is four levels deep and its numbers are
#: far below these; anything beyond is refused before any object is built from it (Python's
#: parser recurses per level and converts integers of any length).
MAX_JSON_DEPTH = 32
MAX_INTEGER_DIGITS = 18
MAX_NUMBER_MAGNITUDE = 1e18


def deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``over`` merged onto ``base``, nested dicts key by key (``over`` wins); neither is modified."""
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def validate(model: type[BaseModel], data: dict[str, Any], what: str):
    """``model.model_validate(data)``, with :class:`ConfigError` naming each bad field."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(str(p) for p in e['loc']) or '(top level)'}: {e['msg']}" for e in exc.errors())
        raise ConfigError(f"invalid {what}: {problems}") from None


def json_depth(text: str, limit: int = MAX_JSON_DEPTH) -> int:
    """Deepest nesting of arrays and objects in ``text`` (outside strings), counted up to
    ``limit + 1``: one pass, no recursion, whatever the document."""
    depth = deepest = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
            if deepest > limit:
                break
        elif ch in "]}":
            depth -= 1
    return deepest


def _bounded_int(what: str, text: str) -> int:
    if len(text.lstrip("-")) > MAX_INTEGER_DIGITS:
        raise MalformedDocument(f"{what}: an integer of {len(text.lstrip('-'))} digits; at most {MAX_INTEGER_DIGITS}")
    return int(text)


def _bounded_float(what: str, text: str) -> float:
    value = float(text)
    if not abs(value) <= MAX_NUMBER_MAGNITUDE:
        shown = text if len(text) <= 24 else text[:20] + "..."
        raise MalformedDocument(
            f"{what}: the number {shown} is out of range (magnitude at most {MAX_NUMBER_MAGNITUDE:g})"
        )
    return value


def _no_constant(what: str, text: str):
    raise MalformedDocument(f"{what}: {text} is not a number JSON allows")


def json_object(text: str | None, what: str) -> dict[str, Any]:
    """A JSON object from outside (a request's options, ``--options``; ``None`` / empty -> {}),
    parsed within the bounds above; :class:`MalformedDocument` otherwise."""
    if not text:
        return {}
    if json_depth(text) > MAX_JSON_DEPTH:
        raise MalformedDocument(f"{what}: nested deeper than {MAX_JSON_DEPTH} levels")
    try:
        value = json.loads(
            text,
            parse_int=lambda t: _bounded_int(what, t),
            parse_float=lambda t: _bounded_float(what, t),
            parse_constant=lambda t: _no_constant(what, t),
        )
    except json.JSONDecodeError as exc:
        raise MalformedDocument(f"{what}: not valid JSON ({exc.msg})") from None
    if not isinstance(value, dict):
        raise MalformedDocument(f"{what}: must be a JSON object")
    return value
