"""Test configuration: float64 for numerical checks (as diffrax's tests do)."""

import os
import sys

import jax

jax.config.update("jax_enable_x64", True)

sys.path.insert(0, os.path.dirname(__file__))
