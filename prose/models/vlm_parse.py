"""Reading a VLM's answer: what a chat-completion body says (:func:`read_completion`: a refusal, an
answer that is all reasoning, one cut off at its token budget, or text), and the JSON value a stage
asked for out of that text (:func:`parse_json_answer`), out of what models wrap around it
(reasoning blocks, Markdown fences, prose, Python-style literals, a truncated tail), checked
against the query's schema (:func:`schema_error`). Used by the client in ``prose.models.vlm`` on
every completion.
"""

from __future__ import annotations

import ast
import json
import logging
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

log = logging.getLogger("prose.models.vlm")

_THINK_BLOCK = re.compile(r"<think>.*?</think>", re.S | re.I)
_FENCE = re.compile(r"```[ \t]*[A-Za-z0-9_+-]*[ \t]*\n?(.*?)(?:```|\Z)", re.S)
_OPENERS = {"[": "]", "{": "}", "(": ")"}
_JSON_TYPES: dict[str, Callable[[Any], bool]] = {
    "array": lambda v: isinstance(v, list),
    "object": lambda v: isinstance(v, dict),
    "string": lambda v: isinstance(v, str),
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
    "boolean": lambda v: isinstance(v, bool),
    "null": lambda v: v is None,
}


def strip_think(text: str) -> tuple[str, bool]:
    """``text`` without reasoning blocks; the flag says an unterminated ``<think>`` was cut off.

    Closed ``<think>...</think>`` blocks go; a lone ``</think>`` (the opening tag was part of
    the chat template) drops everything before it; an unterminated ``<think>`` drops everything
    after it (the model ran out of tokens while thinking)."""
    text = _THINK_BLOCK.sub("", text)
    lower = text.lower()
    close = lower.rfind("</think>")
    if close >= 0:
        text, lower = text[close + len("</think>") :], lower[close + len("</think>") :]
    opened = lower.find("<think>")
    if opened >= 0:
        return text[:opened].strip(), True
    return text.strip(), False


def _scan(text: str, start: int) -> tuple[int | None, list[tuple[int, str]]]:
    """Bracket scan from the opener at ``text[start]``, aware of '...' and "..." strings.

    Returns (index one past the matching closer, or None when the text ends first) and the
    cut points of a truncated text: (index, closers that complete the prefix ``text[:index]``)
    after each complete nested value and string element, and before each comma between array
    elements (never inside an unfinished array element, so a salvaged list holds whole items)."""
    stack: list[str] = []
    cuts: list[tuple[int, str]] = []
    quote = None
    i = start
    while i < len(text):
        ch = text[i]
        if quote:
            if ch == "\\":
                i += 1
            elif ch == quote:
                quote = None
                if stack and stack[-1] == "]":
                    cuts.append((i + 1, "".join(reversed(stack))))
        elif ch in "\"'":
            quote = ch
        elif ch in _OPENERS:
            stack.append(_OPENERS[ch])
        elif ch in "]})":
            if not stack or ch != stack[-1]:
                return None, cuts
            stack.pop()
            if not stack:
                return i + 1, cuts
            cuts.append((i + 1, "".join(reversed(stack))))
        elif ch == "," and stack and stack[-1] == "]":
            cuts.append((i, "".join(reversed(stack))))
        i += 1
    return None, cuts


def _literal(text: str) -> tuple[bool, Any]:
    """(ok, value) of ``text`` as JSON, else as a Python literal (single quotes, True/None)."""
    try:
        return True, json.loads(text)
    except ValueError:
        pass
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError, MemoryError, RecursionError):
        return False, None
    return True, _plain(value)


def _plain(value: Any) -> Any:
    """Python literal -> JSON-like value (tuples and sets become lists)."""
    if isinstance(value, (list, tuple, set)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    return value


def _candidates(text: str, openers: str) -> list[tuple[Any, bool]]:
    """Values found in ``text``: (value, salvaged from a truncated text), best first."""
    ok, value = _literal(text)
    if ok:
        return [(value, False)]
    found = []
    starts = [i for i, ch in enumerate(text) if ch in openers][:20]
    for start in starts:
        end, cuts = _scan(text, start)
        if end is not None:
            ok, value = _literal(text[start:end])
            if ok:
                found.append((value, False))
            continue
        for cut, closers in reversed(cuts[-8:]):
            ok, value = _literal(text[start:cut] + closers)
            if ok:
                found.append((value, True))
                break
        if found:
            break
    return found


def schema_error(value: Any, schema: dict | None, where: str = "answer") -> str | None:
    """Why ``value`` does not fit ``schema`` (None when it does).

    Checks the subset of JSON Schema the stages use: ``type`` (one or a list), ``enum``,
    ``items``, ``properties``, ``required``; other keywords are not checked."""
    if not schema:
        return None
    types = schema.get("type")
    if types is not None:
        types = [types] if isinstance(types, str) else list(types)
        if not any(_JSON_TYPES.get(t, lambda v: False)(value) for t in types):
            return f"{where} is {type(value).__name__}, expected {' or '.join(types)}"
    if "enum" in schema and value not in schema["enum"]:
        return f"{where} = {value!r} is not one of {schema['enum']}"
    if isinstance(value, list) and isinstance(schema.get("items"), dict):
        for i, item in enumerate(value):
            err = schema_error(item, schema["items"], f"{where}[{i}]")
            if err:
                return err
    if isinstance(value, dict):
        missing = [k for k in schema.get("required", []) if k not in value]
        if missing:
            return f"{where} lacks {', '.join(missing)}"
        for key, sub in schema.get("properties", {}).items():
            if key in value:
                err = schema_error(value[key], sub, f"{where}.{key}")
                if err:
                    return err
    return None


def parse_json_answer(text: str | None, schema: dict | None = None) -> tuple[Any, str | None]:
    """The JSON value in a model's answer, as (value, None), or (None, why not).

    Tolerates what models wrap around the answer: ``<think>`` blocks (also an unterminated
    one), Markdown code fences, prose before and after, Python-style literals (single quotes,
    ``True``/``None``, tuples), and a truncated array or object (the complete elements are kept).
    When ``schema`` expects an array and the answer is an object holding exactly one array,
    that array is the answer. The value is checked with :func:`schema_error`.
    """
    if text is None or not text.strip():
        return None, "empty answer"
    body, cut_thinking = strip_think(text)
    if not body:
        return None, (
            "the answer ends inside an unterminated <think> block (out of tokens while thinking?)"
            if cut_thinking
            else "the answer holds only a <think> block"
        )
    want = (schema or {}).get("type")
    openers = {"array": "[", "object": "{"}.get(want, "[{") if isinstance(want, str) else "[{"
    sources = [m.group(1) for m in _FENCE.finditer(body) if m.group(1).strip()] + [body]
    first_error = None
    for source in sources:
        for value, salvaged in _candidates(source.strip(), openers):
            if want == "array" and isinstance(value, dict) and len(value) == 1:
                inner = next(iter(value.values()))
                value = inner if isinstance(inner, list) else value
            err = schema_error(value, schema)
            if err is None:
                if salvaged:
                    log.debug("kept the complete elements of a truncated answer")
                return value, None
            first_error = first_error or err
    if first_error:
        return None, first_error
    return None, f"no JSON value found in the answer ({body[:80]!r}{'...' if len(body) > 80 else ''})"


# ---------------------------------------------------------------------------------------------
# Chat-completion bodies
# ---------------------------------------------------------------------------------------------


def completion_text(payload: dict) -> str:
    """The assistant text of a chat-completion body (content parts joined; "" for a null
    content); KeyError, IndexError or TypeError when the body is not one."""
    message = payload["choices"][0]["message"]
    if not isinstance(message, dict):
        raise TypeError(f"choices[0].message is {type(message).__name__}")
    content = message.get("content")
    if content is None:
        return ""
    if isinstance(content, list):
        return "".join(p.get("text", "") for p in content if isinstance(p, dict))
    if not isinstance(content, str):
        raise TypeError(f"message content is {type(content).__name__}")
    return content


@dataclass(frozen=True)
class Completion:
    """What one chat-completion body answers: ``text`` (the content), ``value`` (the parsed
    answer, None on a failure), ``failure`` (``prose.models.vlm_types.FAILURES`` minus
    ``transport``, None when there is a value) and ``why`` in words, ``refusal`` (the refusal
    text), ``finish_reason`` (as the server gave it)."""

    text: str
    value: Any
    failure: str | None
    why: str | None
    refusal: str | None
    finish_reason: str | None


def _reasoning(message: dict) -> str:
    """The reasoning a server returned beside the content (vLLM / SGLang ``reasoning_content``,
    newer vLLM and OpenRouter ``reasoning``); "" when none."""
    for key in ("reasoning_content", "reasoning"):
        value = message.get(key)
        if isinstance(value, str) and value.strip():
            return value
    return ""


def read_completion(payload: dict, schema: dict | None, max_tokens: int) -> Completion:
    """Judge one chat-completion body, in this order (each a failure, fail closed): a refusal
    (``message.refusal``); an answer that is all reasoning (``reasoning_content`` / ``reasoning``
    or a ``<think>`` block, and no content after it: a thinking model that spent its budget
    thinking); an answer cut off at ``max_tokens`` (``finish_reason: "length"``: never parsed, a
    truncated list would read as a complete one); else the value of the text
    (:func:`parse_json_answer`; ``unparseable`` when there is none)."""
    choice = payload["choices"][0]
    message, finish = choice["message"], choice.get("finish_reason")
    text = completion_text(payload)
    refusal = message.get("refusal")
    if isinstance(refusal, str) and refusal.strip():
        said = refusal.strip()
        return Completion(text, None, "refusal", f"the model refused: {said[:300]}", said, finish)
    reasoning = _reasoning(message)
    if not strip_think(text)[0] and (reasoning or text.strip()):
        why = (
            f"the answer is all reasoning ({len(reasoning) + len(text)} characters) and no content "
            f"(finish_reason {finish!r})"
        )
        return Completion(text, None, "reasoning_only", why, None, finish)
    if finish == "length":
        why = f"the answer was cut off at max_tokens={max_tokens} (finish_reason 'length')"
        return Completion(text, None, "length", why, None, finish)
    value, error = parse_json_answer(text, schema)
    return Completion(text, value, None if error is None else "unparseable", error, None, finish)
