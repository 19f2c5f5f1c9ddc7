"""argparse converters shared by the jitfleet commands: each turns bad input into one clear line."""

from __future__ import annotations

import argparse
import math


def point(text: str) -> tuple[float, float]:
    """'X,Y' in metres."""
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"a point is X,Y (two numbers, e.g. 10,4.5), got {text!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise argparse.ArgumentTypeError(f"a point must be finite, got {text!r}")
    return (x, y)


def positive(name: str):
    """A converter for a finite number > 0; errors name the option."""

    def conv(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} takes a number > 0, got {text!r}") from None
        if not (math.isfinite(v) and v > 0):
            raise argparse.ArgumentTypeError(f"{name} takes a number > 0, got {text!r}")
        return v

    return conv
