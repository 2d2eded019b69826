"""stamics-warp: semantic Gaussian-splatting RGB-D SLAM with Warp kernels."""

__version__ = "0.1.0"
