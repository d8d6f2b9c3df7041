"""The command line (``diffcloth``) and the demo script's argument handling."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from diffcloth import __version__, cli, list_presets

ROOT = Path(__file__).resolve().parents[1]


def test_version_and_info(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.strip() == f"diffcloth {__version__}"
    assert cli.main(["info"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["diffcloth"] == __version__ and info["presets"] == list_presets()
    assert info["machine"]["cores"] >= 1 and info["machine"]["torch"]


def test_demo_rejects_an_unknown_fabric_before_any_work(tmp_path):
    out = tmp_path / "demo"
    run = subprocess.run([sys.executable, str(ROOT / "experiments" / "demo.py"), "--fabric",
                          "velvet", "--out", str(out)], capture_output=True, text=True)
    assert run.returncode == 2
    assert "invalid choice: 'velvet'" in run.stderr and "Traceback" not in run.stderr
    assert not out.exists()
