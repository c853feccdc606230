"""The one way a config dataclass checks its values.

A config's ``__post_init__`` calls ``check_ranges("<section>", self, key=rule, ...)``; each rule
says what a valid value is, so every bad value fails as one line that names the key, the value
and the rule: ``train.steps=0: must be >= 1``. Rules of several keys (``max >= base``) are
rules too, built with the other value in them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Sequence

from framework.core.errors import ConfigError


@dataclass(frozen=True)
class Rule:
    """``ok(value)`` holds for a valid value; ``text`` completes "must be ..."."""

    ok: Callable[[Any], bool]
    text: str


def at_least(low: float) -> Rule:
    return Rule(lambda v: v >= low, f">= {low}")


def above(low: float) -> Rule:
    return Rule(lambda v: v > low, f"> {low}")


def within(low: float, high: float, low_open: bool = False) -> Rule:
    """``[low, high]``, or ``(low, high]`` with ``low_open``."""
    if low_open:
        return Rule(lambda v: low < v <= high, f"in ({low}, {high}]")
    return Rule(lambda v: low <= v <= high, f"in [{low}, {high}]")


def one_of(choices: Sequence[Any]) -> Rule:
    return Rule(lambda v: v in choices, f"one of {', '.join(map(str, choices))}")


def optional(rule: Rule) -> Rule:
    """null, or a value ``rule`` accepts."""
    return Rule(lambda v: v is None or rule.ok(v), f"null or {rule.text}")


def each(rule: Rule) -> Rule:
    """A list whose every value ``rule`` accepts."""
    return Rule(lambda v: all(rule.ok(x) for x in v), f"a list of values {rule.text}")


def colour() -> Rule:
    """An RGB colour: three numbers in [0, 1] (issue 32: ``[1e30, 0, 0]`` trained into NaN,
    blamed on the learning rate)."""
    return Rule(lambda v: len(v) == 3 and all(0.0 <= float(x) <= 1.0 for x in v),
                "an RGB colour: 3 values in [0, 1]")


def box() -> Rule:
    """A box ``[xmin, ymin, zmin, xmax, ymax, zmax]``: six finite numbers, max > min."""
    def ok(v) -> bool:
        values = [float(x) for x in v]
        return len(values) == 6 and all(abs(x) < float("inf") for x in values) and \
            all(hi > lo for lo, hi in zip(values[:3], values[3:]))
    return Rule(ok, "a box [xmin, ymin, zmin, xmax, ymax, zmax] of finite numbers, max > min")


def check_ranges(section: str, values: Any, **rules: Rule) -> None:
    """Raise a ConfigError ``<section>.<key>=<value>: must be <rule>`` for the first key of
    ``values`` that its rule rejects."""
    for key, rule in rules.items():
        value = getattr(values, key)
        if not rule.ok(value):
            shown = repr(value) if isinstance(value, str) else value
            raise ConfigError(f"{section}.{key}={shown}: must be {rule.text}")
