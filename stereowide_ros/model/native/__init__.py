"""The package's C kernels and their ctypes drivers, side by side:

- ``loader``: build (system compiler, private cache, ownership checks) and load;
- ``corr_kernel.c`` + ``corr``: the correlation's per-(pixel, disparity) pass, the feature
  transposes and the per-pixel peak;
- ``sgm_kernel.c`` + ``sgm``: the regularisation (semi-global matching).

model/correlation.py and model/sgm.py keep the math, the torch / numpy references and the
dispatch; docs/design.md ("C kernels") describes the kernels.  The correlation kernels' wrappers
are re-exported here (``native.library()``, ``native.peak_scores`` ...).
"""

from .corr import (  # noqa: F401
    PAD,
    inner_scores,
    learned_scores,
    library,
    peak_scores,
    to_channel_major,
)
from .loader import build, cache_dir, load  # noqa: F401
