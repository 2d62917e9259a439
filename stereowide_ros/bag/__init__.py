"""Recorded stereo through the node's computation: ``stereowide-bag process`` (process.py),
``play`` (play.py), synthetic recordings (synthetic.py), the salvage of damaged ones (salvage.py)
and the rosbags plumbing they share (io.py); the command line is ``cli/bag.py``.

May import: ``model``, ``camera``, ``data``, ``pipeline``, ``evaluation``; not ``ros``."""

from .io import BagError, BagTopics, bag_storage, iter_bag
from .play import PlayConfig, play_bag, playback_qos
from .process import ProcessConfig, ProcessReport, process_bag

__all__ = [
    "BagError",
    "BagTopics",
    "PlayConfig",
    "ProcessConfig",
    "ProcessReport",
    "bag_storage",
    "iter_bag",
    "play_bag",
    "playback_qos",
    "process_bag",
]
