"""The C++ unit tests of the collision core (tests/cpp, GoogleTest): CCD, the projection QP and
impact zones, the QR backward's blocks and envelope Cholesky, the backward records, the CHOLMOD
solver and its reuse, the wind's and the bending angle's closed-form derivatives. The binary is
built by scripts/build_cpp_tests.sh when it is missing or older than a source; a failure lists
the failing GoogleTest names."""

import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BUILD_SCRIPT = ROOT / "scripts" / "build_cpp_tests.sh"
BINARY = ROOT / "build" / "cpp_tests" / "diffcloth_cpp_tests"
SOURCES = [ROOT / "csrc" / "core", ROOT / "tests" / "cpp"]


def _stale() -> bool:
    if not BINARY.exists():
        return True
    built = BINARY.stat().st_mtime
    files = [BUILD_SCRIPT] + [f for d in SOURCES for f in d.rglob("*") if f.is_file()]
    return any(f.stat().st_mtime > built for f in files)


def _failures(report: Path) -> list[str]:
    names = []
    for case in ET.parse(report).getroot().iter("testcase"):
        if case.find("failure") is not None:
            names.append(f"{case.get('classname')}.{case.get('name')}")
    return names


def test_cpp_units(tmp_path):
    if _stale():
        build = subprocess.run(["bash", str(BUILD_SCRIPT)], capture_output=True, text=True)
        assert build.returncode == 0, f"building the C++ tests failed:\n{build.stderr[-6000:]}"
    report = tmp_path / "gtest.xml"
    run = subprocess.run([str(BINARY), f"--gtest_output=xml:{report}"], capture_output=True,
                         text=True)
    failed = _failures(report) if report.exists() else []
    assert run.returncode == 0 and not failed, (
        f"C++ unit tests failed: {', '.join(failed) or '(no report)'}\n{run.stdout[-6000:]}"
    )
    suites = ET.parse(report).getroot()
    assert int(suites.get("tests")) >= 30  # the whole suite ran
