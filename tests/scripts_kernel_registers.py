"""Import shim: scripts/ is not a package, so tests load the CLI module by path."""
import importlib.util
from pathlib import Path

_spec = importlib.util.spec_from_file_location("kernel_registers",
                                               Path(__file__).resolve().parents[1] / "scripts" / "kernel_registers.py")
_mod = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_mod)
blocks_per_sm = _mod.blocks_per_sm
cubin_resources = _mod.cubin_resources
kernel_resources = _mod.kernel_resources
rows = _mod.rows
main = _mod.main
