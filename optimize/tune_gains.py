#!/usr/bin/env python
"""Tune every target's gains (what `make tune` runs): the gradient pipeline under the
deployability requirements of `optimize/default.toml`, each pick judged and checked; see
docs/tuning.md. Options as `flexarm tune`.
"""

import sys

from flexarm_jax.tune_cli import main

if __name__ == "__main__":
    sys.exit(main())  # sets the host devices (--devices) before JAX starts
