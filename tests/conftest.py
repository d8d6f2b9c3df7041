from summary import SECTIONS


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    """Print the figures the tests recorded (errors against references and finite
    differences), one section each."""
    for section, lines in SECTIONS.items():
        terminalreporter.section(section, sep="-")
        for line in lines:
            terminalreporter.write_line("  " + line)
