"""Test configuration: float64 for numerical checks (as diffrax's tests do)."""

import os
import sys

import jax

jax.config.update("jax_enable_x64", True)
# Start the backend now, with the devices of the environment: in-process CLI calls (which set
# one XLA CPU device per core only before the backend starts) then cannot change the device
# count of the tests that follow them in this worker.
jax.devices()

sys.path.insert(0, os.path.dirname(__file__))
