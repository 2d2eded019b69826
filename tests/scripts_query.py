"""Import shim: scripts/ is not a package, so tests load the CLI module by path."""
import importlib.util
from pathlib import Path

_spec = importlib.util.spec_from_file_location("query", Path(__file__).resolve().parents[1] / "scripts" / "query.py")
_mod = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_mod)
main = _mod.main
