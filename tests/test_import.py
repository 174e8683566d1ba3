"""Importing granjax changes no global JAX setting and needs no GPU."""

import os
import subprocess
import sys


def test_import_changes_no_jax_flag():
    code = ("import jax; before = bool(jax.config.jax_enable_x64); import granjax, granjax.cli; "
            "after = bool(jax.config.jax_enable_x64); "
            "print(before, after, jax.default_backend())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "JAX_PLATFORMS": "cpu"})
    before, after, backend = out.stdout.split()
    assert before == after == "False"
    assert backend == "cpu"
