"""TOML text of a run configuration: what a run folder keeps of the config it
ran with (``config.toml``), and what the lab writes for each of its runs. The
text reads back, through the one loader, as the same configuration."""

from __future__ import annotations

import json
from typing import Any

from tp_common.config import RunConfig, as_table


def _value(v: Any) -> str:
    """A TOML value for a config value (number, bool, string, array, inline table)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_value(x)}" for k, x in v.items()) + " }"
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, float):
        return repr(v)  # inf and -inf are TOML too; NaN is never in a table
    return json.dumps(v)  # ints; strings (JSON escapes are valid TOML basic strings)


def dumps(table: dict[str, Any], prefix: str = "") -> str:
    """A TOML text for a nested table of the run configuration's value types."""
    lines, subs = [], []
    for k, v in table.items():
        if isinstance(v, dict):
            subs.append((k, v))
        else:
            lines.append(f"{k} = {_value(v)}")
    out = ""
    if lines:
        out += (f"[{prefix}]\n" if prefix else "") + "\n".join(lines) + "\n\n"
    for k, v in subs:
        out += dumps(v, f"{prefix}.{k}" if prefix else k)
    return out


def config_text(cfg: RunConfig) -> str:
    """The whole resolved configuration ``cfg`` as a TOML file's text, with a
    header saying what it is."""
    head = "# The resolved configuration this run ran with (every key; --config FILE reads it).\n"
    return head + dumps(as_table(cfg))


__all__ = ["config_text", "dumps"]
