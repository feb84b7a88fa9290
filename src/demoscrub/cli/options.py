"""Option types shared by every command: numbers that must be finite, comma-separated lists."""

from __future__ import annotations

import math

import click


class Finite(click.FloatRange):
    """A float in a range that also refuses NaN and infinity (``click.FloatRange`` lets NaN
    through, since every comparison with NaN is false)."""

    name = "finite float"

    def convert(self, value, param, ctx):
        number = click.FLOAT.convert(value, param, ctx)
        if not math.isfinite(number):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        return super().convert(number, param, ctx)


#: Any finite float.
FINITE = Finite()


def comma_list(value: str) -> list[str]:
    """The items of a comma-separated option value, stripped, blanks dropped."""
    return [item.strip() for item in value.split(",") if item.strip()]
