"""Fields of the typed configs: each field declares what it may hold, and a config checks its own fields
when it is built, so a bad value is refused with one line before anything compiles.

    @dataclasses.dataclass(frozen=True)
    class PlannerConfig(Checked):
        horizon: int = setting(10, ("int", 1), "H")

A rule is a tuple: ("int", lo) an int in [lo, MAX_COUNT] (("int", lo, hi): in [lo, hi]); ("float", lo) a finite number >= lo; ("float>", lo) a
finite number > lo; ("unit",) a number in [0, 1]; ("unit>",) in (0, 1]; ("choice", values) one of
values (or of values() where values is callable: a registry filled later); ("bool",); ("sizes",) layer
widths in [1, MAX_WIDTH]; ("letter",) "" or one test task letter; ("letters",) comma-separated letters; ("range",)
empty or two numbers lo <= hi; ("path",) any string. `parse` reads a command line's string by the rule.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from gralb_jax.errors import GralbError, did_you_mean

TEST_LETTERS = "abcdefghijklm"
# Upper bounds of every count and width: far beyond any run these machines hold (a memory estimate refuses the
# impossible ones below them, `experiment.check_memory`), and below the sizes at which XLA's 32-bit loop and
# shape arithmetic overflow (a scan of 1e9 steps aborts the process).
MAX_COUNT = 2**24
MAX_WIDTH = 2**16
RULE_KINDS = ("int", "float", "float>", "unit", "unit>", "choice", "bool", "sizes", "letter", "letters", "range",
              "path")


class FieldError(GralbError):
    """A field's bad value; `within(section)` names the field as the nested config does (section.field)."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field, self.message = field, message

    def within(self, section: str) -> "FieldError":
        name = f"{section}.{self.field}"
        return FieldError(name, self.message.replace(f"{self.field}=", f"{name}=", 1)
                          .replace(f"unknown {self.field} ", f"unknown {name} ", 1))


def setting(default, rule: tuple, doc: str = "", fixed: bool = False, only: tuple = ()):
    """A config field with its rule and a one-line doc; `fixed`: set by the run (e.g. the algorithm), not by
    an override; `only`: the algorithms that use it, where a config is shared by several (an override
    elsewhere is warned about)."""
    if rule[0] not in RULE_KINDS:
        raise ValueError(f"unknown rule kind {rule[0]!r}")
    return dataclasses.field(default=default, metadata={"rule": rule, "doc": doc, "fixed": fixed, "only": only})


def rule_of(cls, name: str) -> tuple:
    return {f.name: f for f in dataclasses.fields(cls)}[name].metadata["rule"]


def choices(rule: tuple) -> tuple:
    values = rule[1]
    return tuple(values() if callable(values) else values)


def check_value(name: str, value: Any, rule: tuple) -> None:
    """Raise FieldError naming `name` where value breaks rule."""
    kind = rule[0]

    def bad(want: str):
        raise FieldError(name, f"config field {name}={value!r}: {want}")

    number = not isinstance(value, bool) and isinstance(value, (int, float))
    if kind == "int":
        hi = rule[2] if len(rule) > 2 else MAX_COUNT
        if isinstance(value, bool) or not isinstance(value, int) or not rule[1] <= value <= hi:
            bad(f"must be an integer in [{rule[1]}, {hi}]")
    elif kind in ("float", "float>", "unit", "unit>"):
        if not number or not math.isfinite(value):
            bad("must be a finite number")
        if kind == "float" and value < rule[1]:
            bad(f"must be >= {rule[1]}")
        if kind == "float>" and value <= rule[1]:
            bad(f"must be > {rule[1]}")
        if kind == "unit" and not 0.0 <= value <= 1.0:
            bad("must be in [0, 1]")
        if kind == "unit>" and not 0.0 < value <= 1.0:
            bad("must be in (0, 1]")
    elif kind == "choice":
        options = choices(rule)
        if value not in options:
            raise FieldError(name, f"unknown {name} {value!r}{did_you_mean(str(value), options)}; "
                                   f"choose from {list(options)}")
    elif kind == "bool":
        if not isinstance(value, bool):
            bad("must be true or false")
    elif kind == "sizes":
        if not isinstance(value, tuple) or any(isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= MAX_WIDTH
                                               for v in value):
            bad(f"must be layer widths in [1, {MAX_WIDTH}], e.g. 64,64")
    elif kind == "letter":
        if value and (not isinstance(value, str) or len(value) != 1 or value not in TEST_LETTERS):
            bad(f"must be one test task letter of {TEST_LETTERS}")
    elif kind == "letters":
        parts = [p.strip() for p in value.split(",")] if isinstance(value, str) else [None]
        if value and (not all(parts) or any(p not in TEST_LETTERS or len(p) != 1 for p in parts)):
            bad(f"must be comma-separated test task letters of {TEST_LETTERS}")
    elif kind == "range":
        if not isinstance(value, tuple) or (value and (len(value) != 2 or not all(map(math.isfinite, value))
                                                       or not 0 <= value[0] <= value[1])):
            bad("must be two numbers g_min,g_max with 0 <= g_min <= g_max")
    elif kind == "path" and not isinstance(value, str):
        bad("must be a path")


def parse(name: str, text: Any, rule: tuple):
    """The value a command line's string means for a field of `rule` (non-strings pass through)."""
    if not isinstance(text, str):
        return tuple(text) if rule[0] in ("sizes", "range") and isinstance(text, list) else text
    kind = rule[0]
    try:
        if kind == "bool":
            if text.lower() in ("1", "true", "yes", "on"):
                return True
            if text.lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError
        if kind == "int":
            return int(text)
        if kind in ("float", "float>", "unit", "unit>"):
            return float(text)
        if kind == "range":
            return tuple(float(v) for v in text.split(",") if v)
        if kind == "sizes":
            return tuple(int(v) for v in text.replace("x", ",").split(",") if v)
    except ValueError:
        want = {"bool": "true or false", "int": "an integer", "range": "two numbers g_min,g_max",
                "sizes": "layer widths, e.g. 64,64"}.get(kind, "a number")
        raise FieldError(name, f"config field {name}={text!r}: expects {want}") from None
    return text


class Checked:
    """A frozen dataclass whose fields carry rules (`setting`): built, it checks each field, then the
    fields together (`check`, a subclass's joint rules)."""

    def __post_init__(self):
        for f in dataclasses.fields(self):
            if "rule" in f.metadata:
                check_value(f.name, getattr(self, f.name), f.metadata["rule"])
        self.check()

    def check(self) -> None:
        """Joint rules of the fields (raise FieldError naming the field at fault)."""


def to_plain(obj) -> dict:
    """A Checked config as a JSON-ready dict (tuples as lists)."""
    return {f.name: list(v) if isinstance(v := getattr(obj, f.name), tuple) else v for f in dataclasses.fields(obj)}


__all__ = ["Checked", "FieldError", "MAX_COUNT", "MAX_WIDTH", "TEST_LETTERS", "check_value", "choices", "parse", "rule_of", "setting", "to_plain"]
