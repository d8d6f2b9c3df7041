"""``make demo``: material estimation on the embedded default scene (``diffcloth demo``).

Usage: python experiments/demo.py [--out results/demo] [--fabric gray-interlock] [--quick]
                                  [--iterations 150] [--fd-iterations 2]

The demo itself is :mod:`diffcloth.demo`, so that the installed package runs it too.
"""

import sys

from diffcloth.demo import main

if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:], prog="demo.py"))
