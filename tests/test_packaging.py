"""The package as a user installs it, and the layout rules of the tree.

- ``pip install`` puts one import namespace into site-packages: ``t2h`` (the wheel is built and
  installed into a clean virtual environment here);
- the package list in pyproject.toml is the tree (every folder with an ``__init__.py``);
- every service declares its own settings table and is registered under that name;
- the import rule: a service never imports another service's modules (allowed: the contract
  ``t2h.schemas``, the libraries ``t2h.services.runtime`` and ``t2h.services.tactile``, its own
  folder); libraries never import services; the contract imports nothing of ours; the harness and
  the tools may read services' pure modules (the world's object catalogue) but never a process's
  Zenoh wiring (``service.py``);
- no key string is written outside ``schemas/keys.py``.
"""
from __future__ import annotations

import ast
import json
import re
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
MAPPED = {"schemas": "t2h.schemas", "services": "t2h.services", "bench": "t2h.bench", "t2h": "t2h"}
LIBRARIES = {"runtime", "tactile"}
SERVICES = {"sensor", "haptics", "autonomy", "sim", "command.quest_bridge", "command.commander",
            "command.script_operator", "console", "recorder"}


def pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def source_modules() -> dict[str, Path]:
    """Every module of the package: dotted name -> file."""
    out = {}
    for folder, name in MAPPED.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = path.relative_to(ROOT / folder).with_suffix("")
            parts = list(rel.parts)
            is_pkg = parts[-1] == "__init__"
            if is_pkg:
                parts = parts[:-1]
            out[".".join([name, *parts])] = path
    return out


def test_the_package_list_is_the_tree():
    listed = set(pyproject()["tool"]["setuptools"]["packages"])
    found = {m for m, p in source_modules().items() if p.name == "__init__.py"}
    assert listed == found, f"pyproject.toml packages: missing {sorted(found - listed)}, stale {sorted(listed - found)}"


def owner(module: str) -> str:
    """Which part of the tree a module belongs to (see the module docstring)."""
    parts = module.split(".")
    if parts[:2] == ["t2h", "schemas"]:
        return "schemas"
    if parts[:2] == ["t2h", "bench"]:
        return "bench"
    if parts[:2] != ["t2h", "services"] or len(parts) < 3:
        return "root"
    if parts[2] == "command" and len(parts) >= 4:
        return "command." + parts[3]
    return parts[2]


def imports_of(module: str, path: Path) -> list[tuple[str, int]]:
    """Every ``t2h.*`` module this file imports (relative imports resolved), with line numbers."""
    tree = ast.parse(path.read_text(), filename=str(path))
    pkg = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target == "t2h" or target.startswith("t2h."):
                found.append((target, node.lineno))
                for a in node.names:  # "from pkg import module"
                    found.append((f"{target}.{a.name}", node.lineno))
        elif isinstance(node, ast.Import):
            found += [(a.name, node.lineno) for a in node.names if a.name.startswith("t2h")]
    return found


def allowed(src: str, module: str, target_module: str) -> bool:
    dst = owner(target_module)
    if dst in ("schemas",) or dst in LIBRARIES or target_module == "t2h":
        return src != "schemas" or dst == "schemas" or target_module == "t2h"
    if src == "schemas":
        return False
    if src in LIBRARIES:
        return dst in LIBRARIES
    if src in SERVICES:
        return dst == src
    if src in ("harness", "tools", "bench", "root", "cli"):
        # may read a service's pure modules, never a process's Zenoh wiring
        return dst == src or not target_module.endswith(".service")
    return False


def test_services_never_import_each_other():
    modules = source_modules()
    bad = []
    for module, path in modules.items():
        src = owner(module)
        for target, line in imports_of(module, path):
            if target not in modules:  # "from pkg import name" where name is not a module
                continue
            if not allowed(src, module, target):
                bad.append(f"{path.relative_to(ROOT)}:{line}: {module} ({src}) imports {target} ({owner(target)})")
    assert not bad, "import rule broken:\n" + "\n".join(bad)


def test_the_import_rule_catches_a_violation():
    # the checker itself: a service reaching into another one is refused; the contract and the
    # libraries are fine
    assert not allowed("autonomy", "t2h.services.autonomy.logic", "t2h.services.haptics.config")
    assert not allowed("runtime", "t2h.services.runtime.service", "t2h.services.sensor.config")
    assert not allowed("schemas", "t2h.schemas.keys", "t2h.services.runtime.config")
    assert not allowed("harness", "t2h.services.harness.up", "t2h.services.haptics.service")
    assert allowed("autonomy", "t2h.services.autonomy.logic", "t2h.services.tactile.detector")
    assert allowed("harness", "t2h.services.harness.up", "t2h.services.sim.objects")


def test_every_service_declares_and_registers_its_settings_table():
    from t2h.services.runtime.config import ServiceSettings, known_sections, settings_model

    registered = known_sections()
    eps = pyproject()["project"]["entry-points"]["t2h.settings"]
    assert registered == eps, "reinstall (pip install -e .): the installed entry points are not pyproject's"
    for section in registered:
        model = settings_model(section)
        assert issubclass(model, ServiceSettings) and model.section == section
        assert section in model.model_fields, f"{model.__name__} has no [{section}] field"
    declared = set()
    for module, path in source_modules().items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ClassDef) and any(getattr(b, "id", "") == "ServiceSettings" for b in node.bases):
                declared.add(f"{module}:{node.name}")
    assert declared == set(registered.values())


def test_no_key_string_outside_keys_module():
    pattern = re.compile(r"""["']t2h/(\{|<|[a-z0-9_]+/)""")
    bad = []
    for module, path in source_modules().items():
        if module == "t2h.schemas.keys":
            continue
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if pattern.search(line) and not line.lstrip().startswith("#"):
                bad.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()}")
    assert not bad, "key strings written by hand (use t2h.schemas.keys):\n" + "\n".join(bad)


@pytest.mark.timeout(600)
def test_the_wheel_installs_only_t2h(tmp_path):
    """Build the wheel, install it into a clean virtual environment, look at what landed."""
    wheels = tmp_path / "wheels"
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--disable-pip-version-check",
                            "-w", str(wheels), str(ROOT)], capture_output=True, text=True, timeout=500)
    assert build.returncode == 0, build.stderr
    (wheel,) = wheels.glob("t2h-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert {t for t in tops if not t.endswith(".dist-info")} == {"t2h"}, sorted(tops)
    assert any(n.startswith("t2h/services/haptics/") for n in names)
    assert {f"t2h/services/console/static/{f}" for f in ("index.html", "app.js", "style.css")} <= set(names)
    assert any(n.startswith("t2h/schemas/") for n in names) and any(n.startswith("t2h/bench/") for n in names)
    assert not any(n.startswith(("t2h/tests/", "tests/")) for n in names)
    meta = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    assert "License-Expression: MIT" in meta

    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    site = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, check=True).stdout.strip())
    before = set(p.name for p in site.iterdir())
    inst = subprocess.run([str(py), "-m", "pip", "install", "--no-deps", "--disable-pip-version-check", str(wheel)],
                          capture_output=True, text=True, timeout=300)
    assert inst.returncode == 0, inst.stderr
    assert "warning" not in (inst.stdout + inst.stderr).lower(), inst.stdout + inst.stderr
    added = set(p.name for p in site.iterdir()) - before
    assert {a for a in added if not a.endswith(".dist-info")} == {"t2h"}, sorted(added)
    dist = next(site.glob("t2h-*.dist-info"))
    if (dist / "top_level.txt").exists():
        assert (dist / "top_level.txt").read_text().split() == ["t2h"]
    # the command works from the installed copy (no dependency needed for --version / --help)
    out = subprocess.run([str(py), "-m", "t2h", "--version"], capture_output=True, text=True, timeout=60,
                         cwd=tmp_path)
    assert out.returncode == 0 and out.stdout.strip() == f"t2h {pyproject()['project']['version']}", out.stderr
    eps = json.loads(subprocess.run([str(py), "-c", "import json, importlib.metadata as m; print(json.dumps("
                                     "sorted(e.name for e in m.entry_points(group='t2h.settings'))))"],
                                    capture_output=True, text=True, check=True, cwd=tmp_path).stdout)
    assert eps == sorted(pyproject()["project"]["entry-points"]["t2h.settings"])
