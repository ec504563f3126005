"""The one way configs and command lines check their values: a refusal names the field, what it got, what is allowed.

Configs call ``need = checks.fields(self)`` in ``__post_init__`` and then ``need(cond, field, allowed)``; command
lines use :func:`arg` as an ``argparse`` ``type``. Every message reads ``Owner.field: got X; allowed: Y``.
"""
from __future__ import annotations

import argparse
import math
from typing import Any, Callable, Optional


def is_int(v, lo: Optional[int] = None, hi: Optional[int] = None) -> bool:
    """``v`` is a Python int (not a bool) within [lo, hi]."""
    return (isinstance(v, int) and not isinstance(v, bool) and (lo is None or v >= lo)
            and (hi is None or v <= hi))


def is_real(v, lo: Optional[float] = None, hi: Optional[float] = None, *, finite: bool = True) -> bool:
    """``v`` is an int or float (not a bool), finite unless ``finite=False``, within [lo, hi]."""
    if not isinstance(v, (int, float)) or isinstance(v, bool) or math.isnan(v):
        return False
    return (not finite or math.isfinite(v)) and (lo is None or v >= lo) and (hi is None or v <= hi)


class InvalidValue(ValueError):
    """A value outside what a field allows (a ``ValueError``, so callers may catch either)."""


def require(cond: bool, owner: str, field: str, given: Any, allowed: Any) -> None:
    """Raise :class:`InvalidValue` ``owner.field: got given; allowed: allowed`` unless ``cond``."""
    if not cond:
        raise InvalidValue(f"{owner}.{field}: got {given!r}; allowed: {allowed}")


def fields(obj) -> Callable[[bool, str, Any], None]:
    """``need(cond, field, allowed)`` for the fields of ``obj`` (a config instance): the value is read from it."""
    owner = type(obj).__name__

    def need(cond: bool, field: str, allowed: Any) -> None:
        require(cond, owner, field, getattr(obj, field), allowed)

    return need


def arg(name: str, cast: Callable[[str], Any], ok: Callable[[Any], bool], allowed: str):
    """An ``argparse`` type: ``cast(text)``, then ``ok(value)``; otherwise ``got TEXT; allowed: ALLOWED`` (argparse
    puts ``argument NAME:`` in front; ``name`` labels the type in ``--help`` errors)."""

    def parse(text: str):
        try:
            v = cast(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"got {text!r}; allowed: {allowed}") from None
        if not ok(v):
            raise argparse.ArgumentTypeError(f"got {text!r}; allowed: {allowed}")
        return v

    parse.__name__ = name
    return parse


def int_arg(name: str, lo: int = 1):
    """An ``argparse`` type for an integer >= ``lo``."""
    return arg(name, int, lambda v: v >= lo, f"an integer >= {lo}")


def seconds_arg(name: str, lo: float = 0.0, strict: bool = True):
    """An ``argparse`` type for a finite number of seconds > ``lo`` (>= with ``strict=False``); nan and inf refused."""
    return arg(name, float, lambda v: math.isfinite(v) and (v > lo if strict else v >= lo),
               f"a finite number {'>' if strict else '>='} {lo:g}")
