"""Train independent DQN learners on a Dec-POMDP: ``python train.py --help``.

A thin shim: the program is :mod:`sb3_sigma.train` (also ``python -m sb3_sigma.train``).
"""

from sb3_sigma.console import run_program
from sb3_sigma.train import main

if __name__ == "__main__":
    raise SystemExit(run_program(main, "train.py"))
