"""Argument types for the ``nima`` command line: numbers in a range, lists of orders and of
positive numbers.

Each raises ``argparse.ArgumentTypeError`` with the value as given, so argparse names the flag.
"""

from __future__ import annotations

import argparse

import numpy as np


def _whole_numbers(text: str, what: str) -> set[int]:
    """'1-5', '1,3,5' or '2' → the numbers named."""
    numbers: set[int] = set()
    try:
        for part in text.split(","):
            part = part.strip()
            if "-" in part:
                lo, hi = (int(x) for x in part.split("-", 1))
                numbers.update(range(lo, hi + 1))
            else:
                numbers.add(int(part))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what} must look like 1-5 or 1,2,3, got {text!r}") from None
    return numbers


def parse_seeds(text: str) -> tuple[int, ...]:
    """'1000-1007' or '3,5,9' → distinct non-negative seeds, ascending."""
    seeds = _whole_numbers(text, "seeds")
    if not seeds or min(seeds) < 0:
        raise argparse.ArgumentTypeError(f"seeds must be whole numbers >= 0, got {text!r}")
    return tuple(sorted(seeds))


def parse_orders(text: str) -> tuple[int, ...]:
    """'1-5', '1,3,5' or '2' → orders; each in 1..5."""
    orders = _whole_numbers(text, "orders")
    if not orders or min(orders) < 1 or max(orders) > 5:
        raise argparse.ArgumentTypeError(f"orders must lie in 1..5, got {text!r}")
    return tuple(sorted(orders))


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None


def positive(text: str) -> float:
    value = _number(text)
    if not (value > 0 and np.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return value


def _whole(text: str, least: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if value < least:
        raise argparse.ArgumentTypeError(f"must be >= {least}, got {text!r}")
    return value


def positive_int(text: str) -> int:
    return _whole(text, 1)


def non_negative_int(text: str) -> int:
    return _whole(text, 0)


def non_negative(text: str) -> float:
    value = _number(text)
    if not (value >= 0 and np.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return value


def fraction(text: str) -> float:
    value = non_negative(text)
    if value >= 1.0:
        raise argparse.ArgumentTypeError(f"must be below 1, got {text!r}")
    return value


def positive_list(text: str) -> tuple[float, ...]:
    """'2.5,5,10' → distinct positive numbers, in the order given."""
    values = tuple(positive(part.strip()) for part in text.split(",") if part.strip())
    if not values or len(set(values)) != len(values):
        raise argparse.ArgumentTypeError(f"must be distinct numbers > 0, like 2.5,10,40, got {text!r}")
    return values
