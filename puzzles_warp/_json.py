"""Compact JSON for the hot paths: clip bodies' headers and the service's link frames.

orjson writes a clip's metadata (a few hundred floats) about ten times faster than the standard
library (8 views of 224x224: 0.03 against 0.29 ms on the dev box), and the pipeline workers write
one such header for every clip they answer. Documents it does not take (integers beyond 64 bits,
non-string keys, lone surrogates) fall back to :func:`json.dumps`, so every document the standard
library writes is still written (:func:`loads` reads such integers back as floats).

Convention:
    Compact (no spaces), keys in insertion order, floats as their shortest round-trip repr; a NaN
    or an infinity is ``null`` (valid JSON, which the standard library's ``NaN`` token is not), on
    both paths: what must survive the trip has to be finite (the service's settings are).
"""

from __future__ import annotations

import json
import math
from typing import Any

import orjson

_OPTIONS = orjson.OPT_SERIALIZE_NUMPY


def dumps(doc: Any) -> bytes:
    """``doc`` as compact UTF-8 JSON bytes."""
    try:
        return orjson.dumps(doc, option=_OPTIONS)
    except TypeError:
        return json.dumps(_finite(doc), separators=(",", ":")).encode()


def loads(data: bytes | bytearray | memoryview | str) -> Any:
    """Parse JSON (strict: no ``NaN`` tokens, as orjson reads it)."""
    return orjson.loads(data)


def _finite(doc: Any) -> Any:
    """``doc`` with NaN and infinities as None (what orjson writes for them)."""
    if isinstance(doc, float):
        return doc if math.isfinite(doc) else None
    if isinstance(doc, dict):
        return {k: _finite(v) for k, v in doc.items()}
    if isinstance(doc, (list, tuple)):
        return [_finite(v) for v in doc]
    return doc
