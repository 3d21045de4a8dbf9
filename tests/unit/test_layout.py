"""The architecture the tree promises (issue 14): drivers/ depends on nothing in rtctl."""

from __future__ import annotations

import ast
import subprocess
import sys

from ..conftest import ROOT

DRIVERS = sorted(p for p in (ROOT / "drivers").glob("*.py"))


def test_every_drivers_module_imports_without_rtctl():
    """In a fresh interpreter: every module of drivers imported, and no rtctl module came
    in with them."""
    code = (
        "import importlib, pkgutil, sys\n"
        "import drivers\n"
        "names = [m.name for m in pkgutil.walk_packages(drivers.__path__, 'drivers.')]\n"
        "for name in names:\n"
        "    importlib.import_module(name)\n"
        "rtctl = sorted(n for n in sys.modules if n == 'rtctl' or n.startswith('rtctl.'))\n"
        "print(' '.join(sorted(names)))\n"
        "assert not rtctl, rtctl\n"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    imported = set(r.stdout.split())
    assert imported == {f"drivers.{p.stem}" for p in DRIVERS if p.stem != "__init__"}


def test_no_drivers_module_names_rtctl_in_an_import():
    """Not even under TYPE_CHECKING or inside a function."""
    found = []
    for path in DRIVERS:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            else:
                continue
            found += [f"{path.name}:{node.lineno} {n}" for n in names
                      if n == "rtctl" or n.startswith("rtctl.")]
    assert not found

