#!/usr/bin/env python3
"""Evaluate the estimator and the closed loop against ground truth.

``python eval.py`` runs the default scenario set (static target at 0.5 m and a
target on the paper's sinusoid, each with vision and with motion-capture feedback,
plus the multi-module ``formation-4`` with vision and with motion capture) and prints
one table; ``python eval.py --help`` lists the options (``--json``,
``--dataset DIR``, ``--out DIR``). Same as ``tpods eval``.
"""

import sys

from tpods_vision.cli import main

if __name__ == "__main__":
    sys.exit(main(["eval", *sys.argv[1:]]))
