"""puzzles_warp._json: orjson's compact JSON, the standard library for what orjson does not take,
the same conventions on both paths."""

from __future__ import annotations

import json
import math

import numpy as np

from puzzles_warp import _json


def test_documents_read_back_as_the_standard_library_writes_them():
    doc = {"seed": 7, "box": [77.86190967620104, 1e-07, -0.0, 1e22], "ok": True, "note": None,
           "name": "café☃", "nested": {"a": [1, 2, {"b": 0.1}]}}
    data = _json.dumps(doc)
    assert isinstance(data, bytes) and b" " not in data  # (compact)
    assert json.loads(data) == doc == _json.loads(data)
    assert list(json.loads(data)) == list(doc)  # (key order kept: equal clips, equal bodies)


def test_numpy_values_are_written_as_their_python_values():
    doc = {"f64": np.float64(1.5), "f32": np.float32(0.1), "i": np.int64(3), "b": np.bool_(True),
           "a": np.array([[1.0, 2.0]], np.float32)}
    assert json.loads(_json.dumps(doc)) == {"f64": 1.5, "f32": 0.1, "i": 3, "b": True, "a": [[1.0, 2.0]]}


def test_non_finite_numbers_are_null_on_both_paths():
    fast = json.loads(_json.dumps({"x": [math.nan, math.inf, -math.inf, 1.0]}))
    slow = json.loads(_json.dumps({"x": [math.nan, math.inf, -math.inf, 1.0], 2 ** 70: 1}))  # (int key: fallback)
    assert fast == {"x": [None, None, None, 1.0]}
    assert slow == {"x": [None, None, None, 1.0], str(2 ** 70): 1}


def test_what_orjson_refuses_the_standard_library_writes():
    assert json.loads(_json.dumps({1: "a"})) == {"1": "a"}
    assert json.loads(_json.dumps({"big": 2 ** 70})) == {"big": 2 ** 70}
    lone = "path-\udc80"  # (a surrogate-escaped byte of a file name)
    assert json.loads(_json.dumps({"p": lone})) == {"p": lone}
