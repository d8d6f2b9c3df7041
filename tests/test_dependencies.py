"""What the project is tested with: every Python package the set-up installs is pinned in
constraints.txt, the package's own dependencies keep ranges, and no code of the project
reaches into a dependency's private names (which a new release may change without notice)."""

from __future__ import annotations

import ast
import re
import shlex
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: pytest's own dependency
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
CODE = ["diffcloth", "tests", "experiments", "benchmarks", "examples"]
# the project's own modules: the package and the test suite's helpers and test modules
FIRST_PARTY = {"diffcloth"} | {p.stem for p in (ROOT / "tests").glob("*.py")}


def _canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def constraints() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, _, version = line.partition("==")
            assert version, f"constraints.txt: {line!r} is not a pin (name==version)"
            pins[_canonical(name)] = version
    return pins


def setup_packages() -> list[str]:
    text = (ROOT / "scripts" / "setup.sh").read_text()
    (value,) = re.findall(r'^PY_PACKAGES="([^"]*)"', text, flags=re.M)
    return shlex.split(value)


def test_every_package_the_setup_installs_is_pinned():
    pins = constraints()
    wanted = setup_packages() + ["torch", "pip", "setuptools", "wheel"]
    missing = [p for p in wanted if _canonical(re.split(r"[=<>\[]", p)[0]) not in pins]
    assert not missing, f"constraints.txt pins none of {missing}"
    # the set-up takes its versions from the constraints, not from pins of its own
    assert not [p for p in setup_packages() if re.search(r"[=<>]", p)]
    assert pins["torch"] == "2.13.0"


def test_extras_are_pinned_and_dependencies_keep_ranges():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    pins = constraints()
    for dep in project["dependencies"]:
        assert "==" not in dep, f"a runtime dependency is pinned: {dep}"
    for extra, deps in project["optional-dependencies"].items():
        for dep in deps:
            assert "==" not in dep, f"extra {extra!r} pins {dep}: the pins live in constraints.txt"
            name = _canonical(re.split(r"[=<>\[;]", dep)[0])
            # the bench extra's peers are optional and not installed by the set-up
            assert extra == "bench" or name in pins, \
                f"extra {extra!r}: {name} is not in constraints.txt"


def _private_uses(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            top = node.module.split(".")[0]
            if top in FIRST_PARTY:
                continue
            parts = node.module.split(".") + [a.name for a in node.names]
            if any(p.startswith("_") and not p.startswith("__") for p in parts):
                found.append(f"{path.relative_to(ROOT)}:{node.lineno} from {node.module} import "
                             + ", ".join(a.name for a in node.names))
        elif isinstance(node, ast.Import):
            for a in node.names:
                parts = a.name.split(".")
                if parts[0] not in FIRST_PARTY and any(p.startswith("_") for p in parts):
                    found.append(f"{path.relative_to(ROOT)}:{node.lineno} import {a.name}")
    text = path.read_text(encoding="utf-8")
    for word in ("conjecture", "_internal"):
        for m in re.finditer(word, text):
            line = text.count("\n", 0, m.start()) + 1
            found.append(f"{path.relative_to(ROOT)}:{line} mentions {word!r}")
    return found


def test_no_code_uses_a_private_name_of_a_dependency():
    found = []
    for folder in CODE:
        for path in sorted((ROOT / folder).rglob("*.py")):
            if path.resolve() != Path(__file__).resolve():
                found += _private_uses(path)
    assert not found, "private names of dependencies:\n" + "\n".join(found)
