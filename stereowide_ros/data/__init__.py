"""Datasets (KITTI 2012/2015, Middlebury, ETH3D, FlyingThings3D loaders), synthetic pairs and
scenes, augmentation and training-patch sampling.

May import: ``model``, ``camera``.  No ROS."""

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
