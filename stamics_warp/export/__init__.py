"""Export of Gaussian maps: OpenUSD (PointInstancer + ParticleField3DGaussianSplat + camera) and PLY.

``pxr`` is imported only inside the USD functions, so importing this package needs no usd-core.
See docs/export.md.
"""
from stamics_warp.export._common import SH_C0, ExportFormat, UpAxis
from stamics_warp.export.checkpoint import CHECKPOINT_NAME, ExportInputs, load_checkpoint_for_export
from stamics_warp.export.ply import PlyOptions, export_ply, read_ply
from stamics_warp.export.scene import export_scene
from stamics_warp.export.usd import UsdLayoutOptions, UsdScene, check_usd, export_usd, read_usd, read_usd_scene

__all__ = [
    "SH_C0", "ExportFormat", "UpAxis",
    "CHECKPOINT_NAME", "ExportInputs", "load_checkpoint_for_export",
    "PlyOptions", "export_ply", "read_ply",
    "export_scene",
    "UsdLayoutOptions", "UsdScene", "check_usd", "export_usd", "read_usd", "read_usd_scene",
]
