"""How a recorded value reads to a person: in `status`, the report's stage table, option help.

No Python reprs in anything a person reads: None is a dash, booleans are yes/no, floats have
four significant digits, tuples and lists are their items, a nested record is `key value`
pairs (`uncertainty: pairs 129, median rotation sigma deg 0.108`), and a count takes the
plural its number asks for.
"""

from __future__ import annotations

from typing import Any


def readable(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, dict):
        return ", ".join(f"{label(k)} {readable(v)}" for k, v in value.items())
    if isinstance(value, (list, tuple)):
        return (
            " ".join(readable(v) for v in value)
            if all(isinstance(v, (int, float)) for v in value)
            else ", ".join(readable(v) for v in value)
        )
    return str(value)


def label(key: str) -> str:
    """A record's key as words: `median_overlap` -> `median overlap`."""
    return str(key).replace("_", " ")


def stats_text(stats: dict) -> str:
    """A stage's stats on one line: `images=29, valid_pairs=129, uncertainty: pairs 129, ...`."""
    parts = []
    for key, value in stats.items():
        parts.append(f"{key}: {readable(value)}" if isinstance(value, dict) else f"{key}={readable(value)}")
    return ", ".join(parts)


def plural(count: int, noun: str, nouns: str | None = None) -> str:
    """`1 pair`, `129 pairs`, `1 PINHOLE camera`."""
    return f"{count} {noun if count == 1 else nouns or noun + 's'}"


def quantity(value: float | None, unit: str, missing: str = "-") -> str:
    """`0.34 px`, or `missing` where there is no value (`no model`)."""
    return missing if value is None else f"{readable(value)} {unit}"


def default_text(value) -> str:
    """An option's default as its help shows it: a float as a float (1.0), a switch on/off, a
    tuple its values (`640, 1280`), never a repr."""
    if value is None or value == "":
        return "none"
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, (list, tuple)):
        return ", ".join(default_text(v) for v in value) if value else "none"
    return str(value)
