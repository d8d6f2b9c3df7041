import json

import pytest
from summary import SECTIONS

SUMMARY_KEY = "diffcloth_summary_sections"


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    """Print the figures the tests recorded (errors against references and finite
    differences), one section each."""
    for section, lines in SECTIONS.items():
        terminalreporter.section(section, sep="-")
        for line in lines:
            terminalreporter.write_line("  " + line)


def pytest_sessionfinish(session, exitstatus):
    """In a pytest-xdist worker: hand the recorded figures to the controller, which prints
    them (``pytest_testnodedown``)."""
    output = getattr(session.config, "workeroutput", None)
    if output is not None:
        output[SUMMARY_KEY] = json.dumps(SECTIONS)


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node, error):
    """pytest-xdist's controller: gather a finished worker's figures."""
    data = getattr(node, "workeroutput", {}).get(SUMMARY_KEY)
    for section, lines in json.loads(data or "{}").items():
        SECTIONS.setdefault(section, []).extend(lines)
