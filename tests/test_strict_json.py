"""Every JSON file the tools write is strict: no NaN or Infinity, which JavaScript and most
strict readers reject; a missing number is null."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from estimator_svc.apps.strict_json import dumps, finite


def _strict_load(text: str) -> object:
    def refuse(token: str) -> object:
        raise ValueError(f"non-standard JSON constant {token}")

    return json.loads(text, parse_constant=refuse)


def test_non_finite_numbers_become_null_at_any_depth() -> None:
    obj = {
        "a": math.nan,
        "b": [1.0, math.inf, {"c": -math.inf, "d": np.float64("nan")}],
        "e": (2.5, "text", None, True, 3),
    }
    assert _strict_load(dumps(obj)) == {
        "a": None,
        "b": [1.0, None, {"c": None, "d": None}],
        "e": [2.5, "text", None, True, 3],
    }
    assert finite(np.float64(1.5)) == 1.5


def test_what_would_not_serialise_is_still_refused() -> None:
    with pytest.raises(TypeError):
        dumps({"x": object()})
