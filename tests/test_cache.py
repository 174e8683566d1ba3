"""The persistent compilation cache (granjax.cache, issue 15): on by default for the CLI, off
with ``--no-cache`` or ``GRANJAX_NO_CACHE=1``, never turned on by importing granjax, and a second
identical CLI process compiles nothing.

The CLI runs here are real processes (``python -m granjax`` or ``granjax.cli.main`` in a fresh
interpreter), since whether a process uses the cache is decided once, at its first compilation.
The refusals (``--N -1``) exit before anything compiles, so they cost an import only.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from granjax import cache, programs

ROOT = Path(__file__).resolve().parents[1]
SIMULATE = ["simulate", "--N", "3", "--t-transient", "0", "--t-average", "0.05", "--dt", "0.01",
            "--batches", "5", "--no-progress", "--json"]

# granjax.cli.main in a new interpreter, counting JAX's persistent-cache events and the program
# store's hits and misses (granjax.programs)
COUNTING = """
import json, sys
import jax
counts = {}
jax.monitoring.register_event_listener(lambda name, **kw: counts.__setitem__(name, counts.get(name, 0) + 1))
from granjax import cli, programs
rc = cli.main(sys.argv[1:])
counts.update({"store_" + k: v for k, v in programs.stats().items()})
sys.stderr.write("CACHE-EVENTS " + json.dumps(counts) + "\\n")
sys.exit(rc)
"""


def _env(**extra):
    e = {k: v for k, v in os.environ.items()  # the session's cache settings (conftest) dropped
         if k not in (cache.ENV_DIR, cache.ENV_OFF, "XLA_FLAGS", programs.ENV_OFF)
         and not k.startswith(("JAX_COMPILATION_CACHE", "JAX_PERSISTENT_CACHE"))}
    e.update(PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
             JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS", "cpu"))
    e.update(extra)
    return e


def _python(args, **env):
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=_env(**env), text=True,
                          capture_output=True, timeout=600)


def _events(stderr: str) -> dict:
    line = [ln for ln in stderr.splitlines() if ln.startswith("CACHE-EVENTS ")][-1]
    return json.loads(line.split(" ", 1)[1])


def test_the_cache_directory_follows_xdg_and_the_override(monkeypatch, tmp_path):
    monkeypatch.delenv(cache.ENV_DIR, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache.default_cache_dir() == tmp_path / "xdg" / "granjax"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert cache.default_cache_dir() == Path("~/.cache/granjax").expanduser()
    monkeypatch.setenv(cache.ENV_DIR, str(tmp_path / "mine"))
    assert cache.default_cache_dir() == tmp_path / "mine"
    for value, off in (("1", True), ("yes", True), ("", False), ("0", False), ("false", False),
                       ("off", False)):
        monkeypatch.setenv(cache.ENV_OFF, value)
        assert cache.cache_disabled_by_env() is off, value


def test_no_cache_flag_is_added_once():
    p = argparse.ArgumentParser()
    cache.add_cache_arguments(p)
    cache.add_cache_arguments(p)  # idempotent: the CLI adds it to every subcommand
    assert p.parse_args([]).no_cache is False
    assert p.parse_args(["--no-cache"]).no_cache is True


def test_importing_granjax_leaves_the_cache_off(tmp_path):
    """The Python API does not turn the cache on: only an explicit call does."""
    code = ("import jax, granjax, granjax.cli, granjax.cache, granjax.reproduce; "
            "c = jax.config; "
            "print(c.jax_compilation_cache_dir, c.jax_persistent_cache_min_compile_time_secs); "
            "where = granjax.cache.enable_compilation_cache(); "
            "print(where, c.jax_compilation_cache_dir, c.jax_persistent_cache_min_compile_time_secs)")
    p = _python(["-c", code], XDG_CACHE_HOME=str(tmp_path))
    assert p.returncode == 0, p.stderr
    before, after = p.stdout.splitlines()
    assert before == "None 1.0"
    want = tmp_path / "granjax"
    assert after == f"{want} {want} 0.0"
    assert want.is_dir()


@pytest.mark.parametrize("how", ["flag", "env", "on"])
def test_the_cli_turns_the_cache_on_unless_told_not_to(tmp_path, how):
    """The cache directory is set up before the command runs (a refusal, here): not with
    --no-cache or GRANJAX_NO_CACHE=1."""
    where = tmp_path / "cache"
    extra = ["--no-cache"] if how == "flag" else []
    env = {cache.ENV_OFF: "1"} if how == "env" else {}
    p = _python(["-m", "granjax", "simulate", "--N", "-1", *extra], XDG_CACHE_HOME=str(tmp_path),
                GRANJAX_CACHE_DIR=str(where), **env)
    assert p.returncode == 2 and "granjax: error: N = -1" in p.stderr, p.stderr
    assert where.is_dir() is (how == "on")


def test_a_second_identical_cli_process_compiles_nothing(tmp_path):
    """After one process has run a command, every program of that command is on disk: the
    drivers' programs (start, advance, marks) in the program store (``granjax.programs``, whole
    executables, so a new process neither traces nor compiles them), the small ones in JAX's
    cache. A second identical process reads them all (no store miss, no JAX cache miss) and
    prints the same numbers. The session's shared cache is used (tests/conftest.py), so the
    first process is cheap when another test compiled the same programs already."""
    where = os.environ.get(cache.ENV_DIR) or str(tmp_path / "cache")
    first = _python(["-c", COUNTING, *SIMULATE], GRANJAX_CACHE_DIR=where)
    assert first.returncode == 0, first.stderr
    stored = list((Path(where) / cache.PROGRAMS_SUBDIR).glob("*.program"))
    assert len(stored) >= 3, stored  # start, advance, marks
    ev1 = _events(first.stderr)
    assert ev1["store_hits"] + ev1["store_misses"] == 3, ev1

    second = _python(["-c", COUNTING, *SIMULATE], GRANJAX_CACHE_DIR=where)
    assert second.returncode == 0, second.stderr
    ev = _events(second.stderr)
    assert ev.get("/jax/compilation_cache/cache_misses", 0) == 0, ev
    assert ev["store_hits"] == 3 and ev["store_misses"] == 0, ev  # start, advance, marks
    drop = ("wall_s", "compile_s")
    j1, j2 = json.loads(first.stdout), json.loads(second.stdout)
    assert {k: v for k, v in j1.items() if k not in drop} == \
        {k: v for k, v in j2.items() if k not in drop}
