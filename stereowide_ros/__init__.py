"""stereowide_ros: widened siamese stereo matching (Brandao et al.) for ROS 2."""

from .model.matcher import DisparityResult, StereoMatcher, resolve_device, to_gray
from .model.network import InferenceConfig, NetworkConfig, StereoNetwork
from .model.readout import ReadoutConfig
from .model.sgm import SgmConfig
from .model.siamese import SiameseConfig

__all__ = [
    "DisparityResult",
    "StereoMatcher",
    "resolve_device",
    "to_gray",
    "InferenceConfig",
    "NetworkConfig",
    "ReadoutConfig",
    "StereoNetwork",
    "SiameseConfig",
    "SgmConfig",
]
__version__ = "0.1.0"
