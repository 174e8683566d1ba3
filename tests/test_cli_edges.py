"""The command line at its edges (issue 17): every failure mode gives its exit code and one
line in granjax's words, and what cannot run is refused before anything is compiled.

Most cases run the CLI in this process (``granjax.cli.main(argv)``, its return value being the
exit code that ``python -m granjax`` exits with, stdout and stderr captured), with every driver
program of granjax replaced by one that fails the test if called: a refusal must come before
any run program is even called, whatever this process compiled before. One case of each kind
also runs as a real ``python -m granjax`` subprocess with ``JAX_LOG_COMPILES=1`` (``process=True``:
the exit code, stdout and stderr of a real process; its stderr must hold no ``Compiling`` line),
as do the cases only a process can show (a full stdout, a real Ctrl-C). Either way a refusal must
be quick. Runs that do happen are tiny (N = 3, a few steps). ``GRANJAX_MAX_MEMORY`` fixes the
memory the estimate may use, so the numbers do not depend on the machine.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import NamedTuple

import jax
import pytest

from granjax import cli

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--N", "3", "--t-transient", "0", "--t-average", "0.05", "--dt", "0.01", "--batches",
        "5", "--no-progress"]
REFUSAL_CPU_S = 10.0  # a refusal in a subprocess: Python, the JAX import and an eval_shape,
# about 3 s of the child's CPU time; a run that compiles its programs first takes longer than
# that. CPU time, not wall time: a loaded box stretches the wall time of the same work (21-34 s
# at load ~19)
REFUSAL_HERE_CPU_S = 3.0  # the same refusal in this process, without the imports: ~0.1 s
MEMORY = "4GiB"  # GRANJAX_MAX_MEMORY of every call unless the test gives its own


def env(**extra):
    e = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
             JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS", "cpu"), JAX_LOG_COMPILES="1",
             GRANJAX_MAX_MEMORY=MEMORY)
    e.pop("XLA_FLAGS", None)
    e.update(extra)
    return e


class Call(NamedTuple):
    """One CLI call: exit code, stdout, stderr lines without JAX's compile log, the full stderr,
    CPU seconds, the XLA compilations it made (names) and whether it ran in a subprocess."""
    rc: int
    out: str
    lines: list
    err: str
    cpu_s: float
    compiled: list
    process: bool


def granjax(*argv, process=False, cwd=None, stdout=subprocess.PIPE, timeout=300, **extra):
    """The CLI with ``argv`` and the environment variables ``extra``: in this process (the
    default: ``_here``) or, with ``process=True``, as ``python -m granjax`` (``_in_a_process``)."""
    if process:
        return _in_a_process(argv, cwd, stdout, timeout, extra)
    assert cwd is None and stdout is subprocess.PIPE, "only a subprocess takes cwd and stdout"
    return _here(argv, extra)


def _in_a_process(argv, cwd, stdout, timeout, extra) -> Call:
    t0 = _children_cpu_s()
    p = subprocess.run([sys.executable, "-m", "granjax", *argv], cwd=cwd or ROOT, env=env(**extra),
                       stdout=stdout, stderr=subprocess.PIPE, text=True, timeout=timeout)
    dt = _children_cpu_s() - t0
    lines = [ln for ln in p.stderr.splitlines() if ln.strip() and not _jax_log(ln)]
    compiled = [ln for ln in p.stderr.splitlines() if ln.startswith("Compiling ")]
    return Call(p.returncode, p.stdout, lines, p.stderr, dt, compiled, True)


class _Watch:
    """The XLA compilations of this process while ``on`` (a ``jax.monitoring`` listener,
    registered once)."""
    on = False
    names: list = []

    @classmethod
    def listen(cls, event, duration, *, fun_name="?", **_):
        if cls.on and event == "/jax/core/compile/backend_compile_duration":
            cls.names.append(f"Compiling {fun_name}")


jax.monitoring.register_event_duration_secs_listener(_Watch.listen)


def _driver_programs():
    """(module, name) of every granjax driver program (``programs.stored_jit``: they carry
    ``.jitted``), in every granjax module imported so far."""
    found = []
    for modname, mod in list(sys.modules.items()):
        if modname == "granjax" or modname.startswith("granjax."):
            for name, obj in list(vars(mod).items()):
                if callable(obj) and hasattr(obj, "jitted"):
                    found.append((mod, name))
    return found


def _no_run(name):
    def called(*_, **__):
        raise AssertionError(f"the CLI called the driver program {name}: a refusal must come "
                             f"before any run")
    return called


def _here(argv, extra) -> Call:
    """``cli.main(argv)`` in this process, stdout and stderr captured, with ``extra`` (and
    ``GRANJAX_MAX_MEMORY``) in the environment and every driver program failing if called."""
    out, err = io.StringIO(), io.StringIO()
    with pytest.MonkeyPatch.context() as mp:
        for k, v in {"GRANJAX_MAX_MEMORY": MEMORY, **extra}.items():
            mp.setenv(k, v)
        for mod, name in _driver_programs():
            mp.setattr(mod, name, _no_run(f"{mod.__name__}.{name}"))
        _Watch.names = []
        _Watch.on = True
        t0 = time.process_time()
        try:
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                rc = cli.main(list(argv))
        finally:
            dt = time.process_time() - t0
            _Watch.on = False
    lines = [ln for ln in err.getvalue().splitlines() if ln.strip()]
    return Call(rc, out.getvalue(), lines, err.getvalue(), dt, list(_Watch.names), False)


def _children_cpu_s() -> float:
    """User + system CPU seconds of the finished child processes of this process."""
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _jax_log(line: str) -> bool:
    # JAX_LOG_COMPILES=1 also logs the persistent compilation cache's hits and writes (the CLI
    # turns the cache on; the test session shares one)
    return (line.startswith(("Compiling ", "Finished ", "Persistent compilation cache ",
                             "Not writing persistent cache entry", "Writing ")) or "jax._src" in line)


def refused(call: Call, *, words=(), flag=None, code=2):
    """A refusal: the exit code, nothing on stdout, one granjax line, no traceback, no
    compilation (not even of a one-operation helper; in this process no run program is even
    called), quick."""
    rc, out, lines, err = call.rc, call.out, call.lines, call.err
    assert rc == code, err
    assert not out
    assert len(lines) == 1, err
    assert lines[0].startswith("granjax: error: "), err
    assert "Traceback" not in err
    for w in words:
        assert w in lines[0], lines[0]
    if flag:
        assert flag in lines[0], lines[0]
    assert not call.compiled, f"refused only after compiling: {call.compiled[:2]}"
    most = REFUSAL_CPU_S if call.process else REFUSAL_HERE_CPU_S
    assert call.cpu_s < most, f"a refusal took {call.cpu_s:.1f} s of CPU"
    return lines[0]
# ------------------------------------------------------------------------ cannot fit

@pytest.mark.parametrize("N", ["1000000", "100000", "40000"])
def test_too_large_N_is_refused_saying_what_fits(N):
    line = refused(granjax("simulate", "--N", N, process=N == "1000000"), flag="(--N)",
                   words=(f"N = {N} needs ~", "GiB", f"the {N} x {N} matrix P",
                          "GiB are available", "at most N ~"))
    most = int(line.split("at most N ~ ")[1].split()[0])
    assert 1000 < most < int(N)


def test_too_many_replicas_are_refused():
    line = refused(granjax("simulate", "--N", "3", "--replicas", "100000000"),
                   flag="(--replicas)", words=("replicas = 100000000", "100000000 runs",
                                               "at most ~", "runs fit"))
    assert "GiB" in line


def test_a_sweep_too_large_names_angles_and_replicas():
    refused(granjax("sweep", "--N", "3000", "--phi-range", "20", "30", "0.1", "--replicas", "8",
                     "--dt", "1e-4"),
            flag="(--replicas)", words=("808 runs (101 parameter sets x 8 replicas)", "runs fit",
                                        "replica"))


def test_a_machine_limit_below_one_run_is_refused():
    refused(granjax("simulate", *TINY, process=True, GRANJAX_MAX_MEMORY="1MiB"),
            words=("N = 3 needs", "not even N = 1"))


def test_malformed_memory_limit_is_bad_input():
    refused(granjax("simulate", *TINY, GRANJAX_MAX_MEMORY="lots"),
            words=("GRANJAX_MAX_MEMORY = 'lots'",))


def test_too_many_devices_are_refused():
    line = refused(granjax("sweep", *TINY, "--phi-range", "20", "22", "1", "--devices", "99"),
                   flag="(--devices)", words=("devices = 99: this machine has",
                                              "emulated CPU devices", "--devices all"))
    assert "visible cpu device" in line


# ------------------------------------------------------------------------ paths

@pytest.fixture()
def a_file(tmp_path):
    f = tmp_path / "a_file"
    f.write_text("keep me\n")
    return f


def test_resume_at_a_file_is_refused(a_file):
    refused(granjax("sweep", *TINY, "--phi-range", "20", "22", "1", "--resume", str(a_file)),
            flag="--resume", words=("is a file, not a folder",))
    assert a_file.read_text() == "keep me\n"
    refused(granjax("simulate", *TINY, "--resume", str(a_file / "sub")), flag="--resume",
            words=("cannot be a folder",))


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc")
def test_paths_that_cannot_be_created_are_refused(tmp_path):
    refused(granjax("sweep", *TINY, "--phi-range", "20", "22", "1", "--resume", "/proc/x",
                    process=True),
            flag="--resume", words=("'/proc/x' cannot be created",))
    refused(granjax("simulate", *TINY, "--resume", "/proc/x"), flag="--resume")
    refused(granjax("reproduce", "--quick", "--out", "/proc/x"), flag="--out",
            words=("out = '/proc/x' cannot be created",))
    fig = tmp_path / "fig3"
    fig.mkdir()
    refused(granjax("plot", str(fig), "--output", "/proc/x.png"), flag="--output",
            words=("output = '/proc/x.png' cannot be written",))


def test_out_at_a_file_and_output_at_a_folder_are_refused(a_file, tmp_path):
    refused(granjax("reproduce", "--quick", "--out", str(a_file)), flag="--out",
            words=("is a file, not a folder",))
    fig = tmp_path / "fig3"
    fig.mkdir()
    refused(granjax("plot", str(fig), "--output", str(tmp_path)), flag="--output",
            words=("is a folder, not a file",))
    refused(granjax("plot", str(tmp_path / "nowhere")), words=("does not exist",))


def test_path_checks_leave_nothing_behind(tmp_path):
    """Checking a new --resume / --out folder creates it only to probe it: a run refused
    afterwards (here for memory) leaves no folder; a file in the path is refused."""
    refused(granjax("simulate", *TINY, "--resume", str(tmp_path / "new" / "ck"),
                     GRANJAX_MAX_MEMORY="1MiB"), words=("N = 3 needs",))
    assert not (tmp_path / "new").exists()
    (tmp_path / "a").write_text("")
    refused(granjax("simulate", *TINY, "--resume", str(tmp_path / "a" / "b")), flag="--resume",
            words=("cannot be a folder",))
    assert (tmp_path / "a").is_file()


# ------------------------------------------------------------------------ checkpoints

def _sweep_resume(ck, process=False):
    return granjax("sweep", *TINY, "--phi-range", "20", "22", "1", "--resume", str(ck), "--json",
                   process=process)


def test_random_bytes_checkpoint_is_refused_and_left_untouched(tmp_path):
    ck = tmp_path / "ck"
    ck.mkdir()
    junk = os.urandom(4096)
    (ck / "batch.npz").write_bytes(junk)
    line = refused(_sweep_resume(ck, process=True),
                   words=(f"the checkpoint {ck / 'batch.npz'} is corrupted or not a granjax "
                          f"checkpoint (it is not an .npz archive); delete it or choose another "
                          f"--resume folder",))
    assert "pickle" not in line
    assert (ck / "batch.npz").read_bytes() == junk


def test_truncated_checkpoint_is_refused_and_left_untouched(tmp_path):
    import numpy as np

    from granjax import checkpoint

    ck = tmp_path / "ck"
    checkpoint.save(ck / "batch.npz", {"leaf0": np.zeros(100)}, {"kind": "granjax.run_batch"},
                    done=0)
    data = (ck / "batch.npz").read_bytes()[:300]
    (ck / "batch.npz").write_bytes(data)
    refused(_sweep_resume(ck), words=("is corrupted or not a granjax checkpoint (a truncated "
                                       "or damaged archive", "delete it"))
    assert (ck / "batch.npz").read_bytes() == data


# ------------------------------------------------------------------------ argparse

def test_no_abbreviations():
    line = refused(granjax("sweep", "--phi", "22", "--phi-range", "20", "22", "1", *TINY),
                   words=("unrecognized arguments: --phi 22", "did you mean --phi-range"))
    assert "ambiguous" not in line
    refused(granjax("simulate", "--rep", "2", *TINY), words=("unrecognized arguments: --rep",
                                                              "--replicas"))
    refused(granjax("simulate", "--jso"), words=("unrecognized arguments: --jso",))


def test_bad_value_and_unknown_command():
    refused(granjax("simulate", "--N", "0"), flag="(--N)", words=("N = 0",))
    refused(granjax("simulate", "--N", "x"), words=("--N",))
    # the stability estimate is numpy on the host: nothing compiled (before, its chain matrix
    # was 15 eager JAX operations, each compiled)
    refused(granjax("simulate", "--N", "3", "--dt", "5", process=True), flag="(--dt)",
            words=("stability limit",))
    refused(granjax("bogus", process=True), words=("invalid choice",))


# ------------------------------------------------------------------------ runs that fail late

def test_write_failure_keeps_the_results(tmp_path):
    """stdout is /dev/full: the run's results go to a fallback file named on stderr, exit 74."""
    if not Path("/dev/full").exists():
        pytest.skip("needs /dev/full")
    with open("/dev/full", "w") as full:
        rc, _, lines, err, *_ = granjax("simulate", *TINY, "--json", cwd=tmp_path, stdout=full,
                                        process=True)
    assert rc == 74, err
    assert "Traceback" not in err and "Exception ignored" not in err
    msg = [ln for ln in lines if ln.startswith("granjax: error: ")]
    assert len(msg) == 1 and "could not write the results to <stdout>" in msg[0], err
    assert "No space left on device" in msg[0]
    kept = Path(msg[0].split("they are kept in ")[1].strip())
    assert kept.parent == tmp_path and kept.name.startswith("granjax-results-")
    j = json.loads(kept.read_text())
    assert j["N"] == 3 and len(j["v_mean"]) == 3 and "versions" in j

    with open("/dev/full", "w") as full:  # the table too: the fallback holds the JSON
        rc, _, lines, err, *_ = granjax("simulate", *TINY, cwd=tmp_path, stdout=full,
                                        process=True)
    assert rc == 74 and "they are kept in" in err


def test_simulation_error_exits_1(monkeypatch):
    from granjax import drivers

    def boom(*a, **k):
        raise drivers.SimulationError("the run at phi = 24 deg (replica 0) blew up near t = 3")
    monkeypatch.setattr(drivers, "simulate", boom)
    rc, out, lines, err, *_ = granjax("simulate", *TINY, "--json")
    assert rc == 1 and not out and "Traceback" not in err
    assert lines == ["granjax: simulation failed: the run at phi = 24 deg (replica 0) blew up "
                     "near t = 3"]


@pytest.mark.parametrize("resume", [True, False])
def test_interrupt_says_how_to_continue(tmp_path, resume, monkeypatch):
    from granjax import drivers

    def stop(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(drivers, "sweep", stop)
    extra = ["--resume", str(tmp_path / "ck")] if resume else []
    rc, out, lines, err, *_ = granjax("sweep", *TINY, "--phi-range", "20", "22", "1", *extra)
    assert rc == 130 and not out and "Traceback" not in err
    if resume:
        assert lines == [f"granjax: interrupted; rerun the same command with --resume "
                         f"{tmp_path / 'ck'} to continue"]
    else:
        assert lines == ["granjax: interrupted; add --resume DIR to make a run resumable"]


def test_ctrl_c_during_a_resumable_sweep_then_resume(tmp_path):
    """A real SIGINT once the first checkpoint is written: exit 130 with the hint; the same
    command then finishes from the checkpoint."""
    ck = tmp_path / "ck"
    # 4 batches of 3000 time units: ~0.8 s each on the 2-core box once compiled, so the
    # interrupt lands inside the run (with batches of 200 it mostly came after the run had
    # finished, and the test skipped)
    argv = [sys.executable, "-m", "granjax", "sweep", "--N", "3", "--t-transient", "0",
            "--t-average", "12000", "--dt", "0.01", "--batches", "4", "--phi-range", "20", "21",
            "1", "--no-progress", "--resume", str(ck), "--json"]
    p = subprocess.Popen(argv, cwd=ROOT, env=env(JAX_LOG_COMPILES="0"), text=True,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        t0 = time.perf_counter()
        while not (ck / "batch.npz").exists() and p.poll() is None:
            if time.perf_counter() - t0 > 240:
                pytest.fail("no checkpoint after 240 s")
            time.sleep(0.05)
        if p.poll() is not None:  # ended before its first checkpoint: it must have finished
            out, err = p.communicate()
            assert p.returncode == 0, err
            pytest.skip(f"the sweep finished before it could be interrupted "
                        f"({time.perf_counter() - t0:.1f} s)")
        t_sig = time.perf_counter()
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    if p.returncode == 0:  # the skip says when, so that a CI log shows why
        pytest.skip(f"the sweep finished before the interrupt arrived (first checkpoint after "
                    f"{t_sig - t0:.1f} s, exit {time.perf_counter() - t_sig:.1f} s after the "
                    f"signal)")
    assert p.returncode == 130, err
    hint = f"granjax: interrupted; rerun the same command with --resume {ck} to continue"
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert hint in lines, err
    # after the hint at most Python warnings (a 'file:line: XWarning: ...' line and its
    # indented source line): once in CI a JAX warning was printed after it while the
    # interpreter shut down (its text was not kept; this message keeps it next time)
    after = lines[lines.index(hint) + 1:]
    assert all(re.match(r"\S+:\d+: \w*Warning: ", ln) or ln.startswith("  ") for ln in after), err
    assert "Traceback" not in err and not out
    done = subprocess.run(argv, cwd=ROOT, env=env(JAX_LOG_COMPILES="0"), text=True,
                          capture_output=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert len(json.loads(done.stdout)["results"]) == 2
