"""The architecture the tree promises (issue 14): drivers/ (installed as rtctl_drivers)
depends on nothing in rtctl, and the loop does no CANopen arithmetic of its own."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

from ..conftest import ROOT

DRIVERS = sorted(p for p in (ROOT / "drivers").glob("*.py"))


def test_every_drivers_module_imports_without_rtctl():
    """In a fresh interpreter: every module of drivers imported, and no rtctl module came
    in with them."""
    code = (
        "import importlib, pkgutil, sys\n"
        "import rtctl_drivers\n"
        "names = [m.name for m in pkgutil.walk_packages(rtctl_drivers.__path__, "
        "'rtctl_drivers.')]\n"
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
    assert imported == {f"rtctl_drivers.{p.stem}" for p in DRIVERS if p.stem != "__init__"}


def imports_of(paths: list[Path], forbidden: tuple[str, ...]) -> list[str]:
    """Each import of a forbidden package (or a module in it) in `paths`: not even under
    TYPE_CHECKING or inside a function."""
    found = []
    for path in paths:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            else:
                continue
            found += [f"{path.relative_to(ROOT)}:{node.lineno} {n}" for n in names
                      if any(n == f or n.startswith(f + ".") for f in forbidden)]
    return found


def test_no_drivers_module_names_rtctl_in_an_import():
    assert not imports_of(DRIVERS, ("rtctl",))


def test_the_install_holds_every_package_of_the_tree_and_no_generic_top_level_name():
    """pyproject lists the packages (drivers/ is mapped to rtctl_drivers, which `find`
    cannot do): a package added to the tree must be added there too."""
    import tomllib

    tool = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    tree = {str(p.parent.relative_to(ROOT)).replace("/", ".")
            for p in (ROOT / "rtctl").rglob("__init__.py")}
    assert set(tool["packages"]) == tree | {"rtctl_drivers"}
    assert tool["package-dir"] == {"rtctl_drivers": "drivers"}
    assert {p.split(".")[0] for p in tool["packages"]} == {"rtctl", "rtctl_drivers"}


def test_every_file_under_rtctl_configs_ships_as_package_data():
    """An install reads its configs and gain files from the package (issue 28): a file added
    to rtctl/configs that no package-data pattern names would be missing from the wheel."""
    import tomllib

    patterns = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"][
        "package-data"]["rtctl"]
    shipped = {p for pattern in patterns for p in (ROOT / "rtctl").glob(pattern)}
    assert shipped == {p for p in (ROOT / "rtctl" / "configs").rglob("*") if p.is_file()}


# Who may not import whom: the offline design and the simulated rig know nothing of the
# runtime, and nothing but the applications knows the applications.
# Runtime and telemetry share the words below both (rtctl/vocabulary.py, rtctl/ring.py,
# rtctl/processes.py), so neither imports the other's package for them.
LAYERS = {
    "design": ("rtctl.runtime", "rtctl.apps", "rtctl.sim", "rtctl.telemetry"),
    "sim": ("rtctl.runtime", "rtctl.apps", "rtctl.design.synth", "rtctl.design.certify"),
    "runtime": ("rtctl.apps",),
    "telemetry": ("rtctl.apps", "rtctl.runtime"),
}
SHARED = ("vocabulary.py", "ring.py", "processes.py", "platform.py")


@pytest.mark.parametrize("package", LAYERS)
def test_each_package_imports_only_the_layers_below_it(package):
    paths = sorted((ROOT / "rtctl" / package).rglob("*.py"))
    assert paths, f"no rtctl/{package}"
    assert not imports_of(paths, LAYERS[package])


def test_the_shared_modules_import_no_package_of_rtctl():
    paths = [ROOT / "rtctl" / name for name in SHARED]
    assert not imports_of(paths, tuple(f"rtctl.{p}" for p in (*LAYERS, "apps")))


def test_only_the_entry_points_import_the_cli():
    """The workflows are functions (rtctl/design/workflow.py): nothing drives the CLI by argv,
    so there is no circle through it (round_trip → cli → identify → round_trip)."""
    others = [p for p in (ROOT / "rtctl").rglob("*.py")
              if p.relative_to(ROOT).as_posix() not in ("rtctl/apps/cli.py", "rtctl/__main__.py")]
    assert not imports_of(others, ("rtctl.apps.cli",))


def test_no_process_of_the_runtime_design_or_telemetry_runs_an_application():
    """A daemon that verifies by running `python -m rtctl.apps.cli gains verify` depends on
    the CLI where no import shows it: no string in those packages names rtctl.apps."""
    found = []
    for package in ("runtime", "design", "telemetry"):
        for path in sorted((ROOT / "rtctl" / package).rglob("*.py")):
            found += [f"{path.relative_to(ROOT)}:{node.lineno} {node.value!r}"
                      for node in ast.walk(ast.parse(path.read_text()))
                      if isinstance(node, ast.Constant) and isinstance(node.value, str)
                      and re.search(r"\brtctl\.apps\b", node.value)]
    assert not found


def od_index_literals(path: Path) -> list[str]:
    """"line: literal" of each hex literal of four digits in the CiA 301 communication area
    (0x1000..0x1FFF) or the CiA 402/406 device profile area (0x6000..0x67FF): object
    indices, which outside drivers/ are named (rtctl_drivers.objects)."""
    text = path.read_text()
    return [f"{node.lineno}: {seg}" for node in ast.walk(ast.parse(text))
            if isinstance(node, ast.Constant) and type(node.value) is int
            and re.fullmatch(r"0[xX][0-9a-fA-F]{4}", seg := ast.get_source_segment(text, node)
                             or "")
            and (0x1000 <= node.value <= 0x1FFF or 0x6000 <= node.value <= 0x67FF)]


def test_no_object_dictionary_index_is_a_bare_number_outside_drivers():
    assert not [f"{p.relative_to(ROOT)}:{hit}" for p in sorted((ROOT / "rtctl").rglob("*.py"))
                for hit in od_index_literals(p)]


def test_the_od_index_pattern_catches_what_it_should(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text("a = 0x6040\nb = 0x1A00\nc = 0x60400010\nd = 0x0200\ne = 4096\n"
                     "f = '0x6041'\n")
    assert od_index_literals(probe) == ["1: 0x6040", "2: 0x1A00"]


# A hex literal of a CAN id's size, 0x0..0x7FF, as a whole token (not 0x6064 or 0x80000000).
CAN_ID = re.compile(r"\b0[xX]0*[0-7]?[0-9a-fA-F]{1,2}\b")


def test_the_loop_holds_no_can_id_literal():
    """COB-IDs and NMT codes are the drivers' (drivers/canopen_ids.py): the loop uses names."""
    loops = sorted((ROOT / "rtctl").rglob("loop*.py"))
    assert loops, "no rtctl/**/loop*.py"
    found = []
    for path in loops:
        for lineno, line in enumerate(path.read_text().splitlines(), start=1):
            code = line.split("#", 1)[0]
            found += [f"{path.relative_to(ROOT)}:{lineno}: {m.group(0)}"
                      for m in CAN_ID.finditer(code)]
    assert not found, "CAN-id literals in the loop: " + ", ".join(found)


def test_the_can_id_pattern_catches_what_it_should():
    for text in ("0x180 + drive_id", "0x200", "0x700+m", "0x080", "bytes([0x05])", "0x7FF", "0x0"):
        assert CAN_ID.search(text), text
    for text in ("0x6064", "0x80000000", "0x1400", "x0x12", "10x80"):
        assert not CAN_ID.search(text), text


def test_the_readmes_first_install_has_the_extras_its_examples_use_and_the_daemons_not_plot():
    """`rtctl demo`'s summary points to `rtctl plot` (matplotlib) and the README designs gains
    (synth): its first command installs both; tools/install, the daemon's, draws nothing."""
    import tomllib

    first = re.search(r"pip install -e '\.\[([a-z,]+)\]'", (ROOT / "README.md").read_text())
    assert first, "the README's first command is no `pip install -e '.[...]'`"
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"][
        "optional-dependencies"]
    assert {"synth", "plot"} <= set(first[1].split(",")) <= set(extras)
    # No extra in the daemon's venv: `pip install "$src"`, never "$src[...]".
    assert not re.search(r"pip\"? install[^\n]*\[", (ROOT / "tools" / "install").read_text())


def test_constraints_pin_every_dependency_and_extra_and_tools_test_installs_with_them():
    """constraints.txt pins each name pyproject depends on, extras too: a dependency added
    without its pin would be installed at whatever version the day gives."""
    import tomllib

    def name(requirement: str) -> str:
        return re.sub(r"[-_.]+", "-", re.match(r"[A-Za-z0-9._-]+", requirement)[0]).lower()

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    wanted = [*project["dependencies"], *(r for extra in project["optional-dependencies"].values()
                                         for r in extra)]
    lines = [line for line in (ROOT / "constraints.txt").read_text().splitlines()
             if line and not line.startswith("#")]
    pins = [name(line) for line in lines if re.fullmatch(r"[A-Za-z0-9._-]+==[0-9][\w.]*", line)]
    assert len(pins) == len(lines), lines  # nothing but name==version
    assert len(set(pins)) == len(pins), pins
    assert {name(r) for r in wanted} <= set(pins)
    assert "-c constraints.txt" in (ROOT / "tools" / "test").read_text()


MAX_LINES = 450


def test_a_module_over_450_lines_says_why_on_its_first_line():
    long = {p.relative_to(ROOT).as_posix(): p.read_text().splitlines()
            for p in (*(ROOT / "rtctl").rglob("*.py"), *(ROOT / "drivers").glob("*.py"))}
    unexplained = [f"{name} ({len(lines)} lines)" for name, lines in sorted(long.items())
                   if len(lines) > MAX_LINES
                   and not re.fullmatch(r"# Over 450 lines: .{10,}\.", lines[0])]
    assert not unexplained, "a module that long needs a one-line reason at its top"
