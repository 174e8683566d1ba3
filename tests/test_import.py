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


def test_diffrax_is_imported_only_when_its_solvers_are_asked_for():
    """Importing granjax and the CLI (the stick-slip path) does not import diffrax (~0.6 s of a
    CLI process); asking for the naive method's solver class does (its first step does that)."""
    code = ("import sys; import granjax, granjax.cli; a = 'diffrax' in sys.modules; "
            "from granjax.integrators.rk4_solvers import ClassicalRK4; "
            "print(a, 'diffrax' in sys.modules, ClassicalRK4.__name__)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert out.stdout.split() == ["False", "True", "ClassicalRK4"]
