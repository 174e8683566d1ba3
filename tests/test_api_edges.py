"""Friendly at the edges (issue 17): wrong types give a one-line ``TypeError`` naming the
argument, an empty averaging window is refused, more batches than steps is said, the compile
wait is announced on stderr (never on the ``--json`` stdout), the progress bar is tqdm's."""

import json
import time
import warnings

import jax
import numpy as np
import pytest

import granjax
from granjax import Params, RunSpec, cli, drivers, progress, ramp

P = Params.from_degrees(N=3, phi=24.0)
TINY = ["--N", "3", "--t-transient", "1", "--t-average", "2", "--dt", "0.01"]


# ------------------------------------------------------------------------ types

@pytest.mark.parametrize("call", [
    lambda run: granjax.simulate(P, run),
    lambda run: granjax.sweep(P, [20.0, 24.0], run),
    lambda run: drivers.run_pile(P, jax.random.PRNGKey(0), run),
    lambda run: ramp.ramp(P, run, phi_from_deg=20.0, phi_to_deg=21.0),
    lambda run: ramp.steady_point(P, run),
], ids=["simulate", "sweep", "run_pile", "ramp", "steady_point"])
@pytest.mark.parametrize("bad", [dict(dt=0.01, t_average=2.0), "RunSpec()", 0.01],
                         ids=["dict", "str", "float"])
def test_a_run_that_is_not_a_runspec_is_a_type_error(call, bad):
    with pytest.raises(TypeError, match=r"^run must be a granjax\.RunSpec") as e:
        call(bad)
    assert "\n" not in str(e.value)
    if isinstance(bad, dict):
        assert "RunSpec(**settings)" in str(e.value)


@pytest.mark.parametrize("call", [
    lambda p: granjax.simulate(p, RunSpec()),
    lambda p: granjax.sweep(p, [20.0], RunSpec()),
    lambda p: drivers.run_pile(p, jax.random.PRNGKey(0), RunSpec()),
    lambda p: ramp.ramp(p, RunSpec(), phi_from_deg=20.0, phi_to_deg=21.0),
], ids=["simulate", "sweep", "run_pile", "ramp"])
@pytest.mark.parametrize("bad", [dict(N=3, phi=24.0), 24.0, None], ids=["dict", "float", "None"])
def test_params_that_are_not_params_is_a_type_error(call, bad):
    with pytest.raises(TypeError, match=r"^params must be a granjax\.Params"):
        call(bad)


def test_string_angles_of_a_sweep_are_a_type_error():
    with pytest.raises(TypeError, match=r"^phis_deg = '24' is a str"):
        granjax.sweep(P, "24", RunSpec())


def test_a_string_angle_never_reaches_the_driver():
    with pytest.raises(TypeError, match=r"^phi = '24' is a str: it must be a real number in degrees"):
        Params.from_degrees(N=3, phi="24")


# ------------------------------------------------------------------------ the averaging window

@pytest.mark.parametrize("call", [
    lambda run: granjax.simulate(P, run),
    lambda run: granjax.sweep(P, [20.0, 24.0], run),
    lambda run: drivers.run_batch(P, run),
], ids=["simulate", "sweep", "run_batch"])
def test_an_empty_window_is_refused_not_reported_as_a_pile_at_rest(call):
    # t_average = 0 would give H_b = 0, v = 0: "a pile at rest", not "no data"
    with pytest.raises(ValueError, match=r"^t_average = 0 holds no averaging window.*t_average >= dt"):
        call(RunSpec(dt=0.01, t_transient=1.0, t_average=0.0))


def test_an_empty_window_is_still_a_valid_runspec():
    # granjax.sensitivity prepares states with t_average = 0 (run_pile-level, no statistics)
    assert RunSpec(t_average=0.0).n_steps(0.0) == 0


def test_the_cli_refuses_t_average_0_naming_the_flag(capsys):
    rc = cli.main(["simulate", "--N", "3", "--t-transient", "1", "--t-average", "0", "--json"])
    out, err = capsys.readouterr()
    assert rc == 2 and out == ""
    assert err.startswith("granjax: error: t_average = 0 holds no averaging window")
    assert "(--t-average)" in err and len(err.strip().splitlines()) == 1


def test_a_one_pile_window_shorter_than_a_chunk_is_refused():
    with pytest.raises(ValueError, match=r"^t_average = 0.2 holds no averaging window.*chunk"):
        ramp.steady_point(P, RunSpec(dt=0.01, t_transient=0.0, t_average=0.2))


def test_more_batches_than_steps_is_said_with_both_numbers():
    run = RunSpec(dt=0.01, t_transient=1.0, t_average=0.05, batches=100)
    with pytest.warns(UserWarning, match=r"^batches = 100 is more than the 5 steps of the "
                                         r"averaging window") as w:
        res = granjax.simulate(P, run, progress=False)
    assert w[0].filename == __file__  # points at the caller
    assert res.run["batches"] == 5 and res.to_json()["batches"] == 5
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # enough steps: nothing said
        granjax.simulate(P, RunSpec(dt=0.01, t_transient=1.0, t_average=0.05, batches=5),
                         progress=False)


def test_the_cli_says_when_batches_are_clamped(capsys):
    rc = cli.main(["simulate", *TINY, "--batches", "100000", "--json", "--no-progress"])
    out, err = capsys.readouterr()
    assert rc == 0
    assert json.loads(out)["batches"] == 200
    assert "granjax: warning: batches = 100000 is more than the 200 steps" in err


def test_more_batches_than_chunks_in_a_one_pile_run_is_said():
    run = RunSpec(dt=0.01, t_transient=0.0, t_average=2.0, batches=5)
    with pytest.warns(UserWarning, match=r"^batches = 5 is more than the 2 chunks"):
        pt = ramp.steady_point(P, run)
    assert pt["durations"].shape == (2,)


# ------------------------------------------------------------------------ progress

class Eager(progress.Compiling):
    """The compile notice at once (a compilation found in the cache shows it too)."""

    seen = []

    def __enter__(self):
        Eager.seen.append((self.label, self.enabled))
        super().__enter__()
        if self.enabled:
            self.show()
        return self


def test_compile_notice_goes_to_stderr_never_to_the_json(capsys, monkeypatch):
    monkeypatch.setattr(drivers, "Compiling", Eager)
    Eager.seen.clear()
    rc = cli.main(["simulate", *TINY, "--json", "--progress"])
    out, err = capsys.readouterr()
    assert rc == 0
    json.loads(out)  # stdout: exactly the JSON object
    assert "compiling" not in out and "simulate: compiling... done (" in err
    assert Eager.seen == [("simulate", True)]
    Eager.seen.clear()
    rc = cli.main(["simulate", *TINY, "--json", "--no-progress"])
    out, err = capsys.readouterr()
    assert rc == 0 and "compiling" not in err and Eager.seen == [("simulate", False)]


def test_compile_notice_waits_for_a_slow_compilation(capsys):
    with progress.Compiling("sweep", True, delay=0.05):
        time.sleep(0.3)
    err = capsys.readouterr().err
    assert err.startswith("sweep: compiling... done (") and err.endswith(" s)\n")
    with progress.Compiling("sweep", True, delay=5.0):  # quick (cached): nothing shown
        pass
    with progress.Compiling("sweep", False, delay=0.0):  # disabled: nothing shown
        time.sleep(0.05)
    assert capsys.readouterr().err == ""
    with pytest.raises(RuntimeError):
        with progress.Compiling("sweep", True, delay=0.01):
            time.sleep(0.1)
            raise RuntimeError
    assert capsys.readouterr().err == "sweep: compiling...\n"  # the line is ended


def test_progress_keeps_its_interface_and_draws_on_stderr(capsys):
    bar = progress.Progress(1000, "ramp", True)
    for _ in range(4):
        bar.update(250)
    bar.close()
    out, err = capsys.readouterr()
    assert bar.done == 1000 and bar.total == 1000 and out == ""
    assert "ramp" in err and "100%" in err
    quiet = progress.Progress(0, "ramp", False)
    quiet.update(5)
    quiet.close()
    assert quiet.done == 5 and quiet.total == 1 and capsys.readouterr().err == ""


def test_a_sweep_checks_all_its_angles_before_running(monkeypatch):
    seen = []
    real = drivers.check_inputs
    monkeypatch.setattr(drivers, "check_inputs", lambda *a, **k: (seen.append(a), real(*a, **k)))
    with pytest.raises(ValueError):  # refused after the checks, before anything compiles
        granjax.sweep(P, [20.0, 24.0], RunSpec(dt=0.01, t_average=0.0))
    assert len(seen) == 1 and np.shape(seen[0][0].phi) == (2,)


# ------------------------------------------------------------------------ memory

def test_a_batch_too_large_for_memory_is_refused_before_compiling(monkeypatch):
    monkeypatch.setenv("GRANJAX_MAX_MEMORY", "1GiB")
    with pytest.raises(ValueError, match=r"^N = 100000 needs ~.*at most N ~"):
        granjax.simulate(Params.from_degrees(N=100000), RunSpec(dt=1e-4))
    with pytest.raises(ValueError, match=r"^replicas = 1000000: .*runs fit"):
        granjax.sweep(Params.from_degrees(N=3), [20.0, 24.0], RunSpec(dt=0.01, replicas=10**6))


def test_check_inputs_asks_resources_for_the_whole_batch(monkeypatch):
    seen = []
    monkeypatch.setattr(drivers.resources, "check_fits", lambda *a: seen.append(a))
    drivers.check_inputs(Params.from_degrees(N=3, phi=np.array([20.0, 22.0, 24.0])),
                         RunSpec(replicas=2), devices=None)
    drivers.check_inputs(P, RunSpec(), n_runs=7, devices=1)
    assert [(a[0].N, a[2], a[3]) for a in seen] == [(3, 6, None), (3, 7, 1)]
