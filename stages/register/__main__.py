"""`python -m stages.register DATA --out OUT`: the same as `python -m pipeline register`
(one command line for every stage: options, presets, exit codes)."""

from __future__ import annotations

import sys

from pipeline.__main__ import main

if __name__ == "__main__":
    raise SystemExit(main(["register", *sys.argv[1:]]))
