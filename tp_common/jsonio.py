"""JSON output files (``metrics.json``, ``results.json``) that every JSON reader
accepts: a number that is not finite (a figure with nothing to measure, such
as the NIS of an estimator that has none) is written as ``null``, never as the
``NaN`` or ``Infinity`` that Python's ``json`` writes by default and browsers,
``jq`` and strict parsers refuse."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any


def finite(obj: Any) -> Any:
    """``obj`` with every non-finite float (in dicts, lists and tuples) as None."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite(v) for v in obj]
    return obj


def dumps(obj: Any, **kwargs: Any) -> str:
    """``json.dumps`` of :func:`finite` of ``obj``; refuses anything non-finite left."""
    import json

    return json.dumps(finite(obj), allow_nan=False, **kwargs)


def write_atomic(path: Path, obj: Any) -> None:
    """Write ``obj`` to ``path`` as :func:`dumps` does, atomically: a reader, or a
    crash at any instant, finds the old file whole or the new one whole (a
    temporary file beside it, fsync, rename). Durable once it returns."""
    import os

    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with tmp.open("w") as f:
            f.write(dumps(obj, indent=2))
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
