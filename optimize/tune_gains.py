#!/usr/bin/env python
"""Robust gain tuning of every target (what `make tune` runs); see docs/tuning.md.

Per target: screen 10^4 Sobol candidates on the exact law, score the best on the margin
objective, polish them with smoothed minimax gradients and an exact line search, and judge
the best (SPEC 10). ``--compare`` runs the gradient pipeline, random search and CMA-ES at
equal runs on 3 seeds (`make tune-compare`). Options as `flexarm tune`.
"""

import sys

from flexarm_jax.tune_cli import main

if __name__ == "__main__":
    sys.exit(main())  # sets the host devices (--devices) before JAX starts
