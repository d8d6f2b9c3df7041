import json
from pathlib import Path

import pytest
from summary import FIGURES, SECTIONS

SUMMARY_KEY = "diffcloth_summary_sections"
FIGURES_KEY = "diffcloth_figures"


def pytest_addoption(parser):
    parser.addoption("--figures", metavar="PATH", default=None,
                     help="write the figures that tests keep for the documents' tables "
                          "(summary.figure) to this JSON file")


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    """Print the figures the tests recorded (errors against references and finite
    differences), one section each."""
    for section, lines in SECTIONS.items():
        terminalreporter.section(section, sep="-")
        for line in lines:
            terminalreporter.write_line("  " + line)


def pytest_sessionfinish(session, exitstatus):
    """In a pytest-xdist worker: hand the recorded figures to the controller, which prints
    them (``pytest_testnodedown``); in the controller (or a run without workers), write the
    kept figures to ``--figures PATH``."""
    output = getattr(session.config, "workeroutput", None)
    if output is not None:
        output[SUMMARY_KEY] = json.dumps(SECTIONS)
        output[FIGURES_KEY] = json.dumps(FIGURES)
        return
    path = session.config.getoption("figures")
    if path:
        from diffcloth.runinfo import machine_info

        data = {"machine": machine_info(), "exitstatus": int(exitstatus),
                "tests": [str(a) for a in session.config.args], "figures": FIGURES}
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node, error):
    """pytest-xdist's controller: gather a finished worker's figures."""
    output = getattr(node, "workeroutput", {})
    for section, lines in json.loads(output.get(SUMMARY_KEY) or "{}").items():
        SECTIONS.setdefault(section, []).extend(lines)
    for table, cases in json.loads(output.get(FIGURES_KEY) or "{}").items():
        FIGURES.setdefault(table, {}).update(cases)
