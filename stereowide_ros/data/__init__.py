"""Datasets, synthetic pairs and patch sampling (no ROS imports)."""

from .datasets import DatasetError, StereoSample, load_entry, load_split, read_split
from .synthetic import SyntheticConfig, make_dataset, make_pair

__all__ = [
    "DatasetError",
    "StereoSample",
    "load_entry",
    "load_split",
    "read_split",
    "SyntheticConfig",
    "make_dataset",
    "make_pair",
]
