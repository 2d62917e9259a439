"""The typed configs' flags for TrainConfig and AdaptConfig: pipeline/flags.py's public names
(they live there, below ``evaluation``, so that EvalConfig is declared with them too)."""

from ..pipeline.flags import (
    each_value,
    flag,
    flag_name,
    float_min,
    fraction,
    int_min,
    one_of,
    optional,
    shown,
)

__all__ = [
    "each_value",
    "flag",
    "flag_name",
    "float_min",
    "fraction",
    "int_min",
    "one_of",
    "optional",
    "shown",
]
