"""nusc_flowgt: scene-flow ground truth for nuScenes multi-sweep LiDAR (numpy only, no torch)."""
import os

# Numba's vector math (Intel SVML, where the icc_rt package is installed) differs from the C library in
# the last bit; builds must write the same bytes on every machine (nusc_flowgt._libm).
os.environ.setdefault("NUMBA_DISABLE_INTEL_SVML", "1")

from nusc_flowgt.errors import FlowGTError  # noqa: E402

__version__ = "0.1.0"
__all__ = ["FlowGTError", "__version__"]
