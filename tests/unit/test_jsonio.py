"""Output JSON is strict JSON: non-finite figures are null, not NaN."""

from __future__ import annotations

import json
import math

from tp_common import jsonio


def test_non_finite_numbers_are_written_as_null_everywhere() -> None:
    obj = {"a": math.nan, "b": [1.0, math.inf, {"c": -math.inf}], "d": (2, "x"), "e": 0.5}
    text = jsonio.dumps(obj)
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"a": None, "b": [1.0, None, {"c": None}], "d": [2, "x"], "e": 0.5}
