"""Evaluate a finished run: ``python evaluate.py RUN_DIR``, see ``--help``.

A thin shim: the program is :mod:`sb3_sigma.evaluate` (also ``python -m sb3_sigma.evaluate``).
"""

from sb3_sigma.console import run_program
from sb3_sigma.evaluate import main

if __name__ == "__main__":
    raise SystemExit(run_program(main, "evaluate.py"))
