"""dzc's JSON text (dzc._io.dumps_json): strict, and readable where it is big."""
from __future__ import annotations

import json
import math

import numpy as np

from dzc._io import _ONE_LINE_MIN, dumps_json, strict_json


def test_columns_are_one_line_each_and_the_values_survive():
    obj = {"x_px": np.linspace(0, 1, 50), "ids": list(range(20)), "short": [1.5, 2.5],
           "nested": [{"a": [float("nan")] * 10, "b": np.float32(2.5)}], "kind": ["identified"] * 12,
           "mixed": [1, [2, 3]] * 5}
    text = dumps_json(obj)
    back = json.loads(text)
    assert back["x_px"] == np.linspace(0, 1, 50).tolist() and back["ids"] == list(range(20))
    assert back["nested"][0]["a"] == [None] * 10 and back["nested"][0]["b"] == 2.5
    assert back["mixed"] == [1, [2, 3]] * 5
    lines = text.splitlines()
    assert any(line.strip().startswith('"x_px": [0.0,') and line.rstrip().endswith("1.0],") for line in lines)
    assert sum('"short"' in line for line in lines) == 1 and len(back["short"]) < _ONE_LINE_MIN
    assert "NaN" not in text and "Infinity" not in text


def test_strings_like_the_placeholders_are_data():
    obj = {"s": "\x000\x00", "col": [1.0] * 10, "t": "\\u0000 0"}
    assert json.loads(dumps_json(obj)) == obj


def test_strict_json_of_arrays_and_lists_with_non_finite_values():
    a = np.array([1.0, np.nan, np.inf, -2.0])
    assert strict_json(a) == [1.0, None, None, -2.0]
    assert strict_json([1.0, math.nan, "x", None, True]) == [1.0, None, "x", None, True]
    assert strict_json((np.int64(3), np.bool_(True))) == [3, True]
    assert type(strict_json([np.float64(1.5)] * 3)[0]) is float
    assert dumps_json({"a": 1}, indent=None) == '{"a": 1}\n'
