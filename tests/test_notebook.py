"""The notebooks run top to bottom in a real Jupyter kernel, and the outputs stored in them are
current.

The notebooks are stored with their outputs (text and figures as PNG), so that a reader sees
them on the repository page. Each one is executed here by ``nbclient`` in a fresh ``ipykernel``
running this interpreter (``sys.executable``, through a kernel spec written to a temporary
folder: no ``ipykernel install`` step is needed), with a timeout per cell; any cell error fails.
A check cell appended to the run (never stored) asserts a few things about its results. Then the
stored outputs are compared with the fresh ones:

* the code cells are those the stored outputs came from (a hash of every code cell is stored in
  the notebook's metadata, ``granjax.code_sha256``, when its outputs are refreshed);
* every code cell gives the same kinds of output (printed text, figures) as in the fresh run;
* the printed text (stdout and ``text/plain`` results; not the images, not stderr) is the same
  once normalised: wall times ("12.3 s") are masked, and every other number must agree to
  ``SIG_DIGITS`` significant digits. The piles are chaotic: a change of the last bit anywhere
  (another jaxlib, another CPU's vector code) changes their averages at the level of their error
  bars. The numbers are therefore compared where the floating-point operations are the same
  as when the outputs were stored (the same jax, jaxlib, numpy and CPU: ``granjax.outputs_from``
  in the metadata); elsewhere a warning says they were not, and the text around them still is.

Most of a notebook's time is compiling. Within a test session the kernels share a JAX
compilation cache (a temporary folder, or ``JAX_COMPILATION_CACHE_DIR`` when set: a folder kept
between sessions makes the next ones faster; the same compiled programs give the same numbers),
and the notebooks use the same shapes (N = 20, 2 replicas, sweeps of 5 angles), so that a later
one reuses the programs of an earlier one; without xdist two kernels run at a time (``Runs``).

Refresh the stored outputs (re-execute, cold, and save) after changing a notebook or what the
package prints or computes::

    python tests/test_notebook.py --refresh                    # all three
    python tests/test_notebook.py --refresh quickstart.ipynb   # one
    python tests/test_notebook.py --check                      # compare, without pytest
"""

from __future__ import annotations

import contextlib
import copy
import difflib
import hashlib
import json
import math
import os
import platform
import re
import sys
import tempfile
import time
import warnings
from pathlib import Path

import pytest

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
NAMES = ("exploration.ipynb", "quickstart.ipynb", "sensitivity.ipynb")
CELL_TIMEOUT_S = 300          # per cell (the longest takes ~1 min on a loaded 2-core box)
STARTUP_TIMEOUT_S = 120       # kernel start
SIG_DIGITS = 4                # numbers of the printed text compared to this many digits
PARALLEL = min(2, os.cpu_count() or 1)  # kernels at a time in a test session without xdist
RUN_ORDER = ("sensitivity.ipynb", "exploration.ipynb", "quickstart.ipynb")  # the longest first
KERNEL = "granjax-test-python"
REFRESH = "python tests/test_notebook.py --refresh {name}"

# Run in the kernel after the notebook's own cells (not stored): the notebook's results.
COMMON_CHECK = """
import sys as _sys
import jax.numpy as _jnp
assert _sys.executable == {executable!r}, f"the kernel runs {{_sys.executable}}"
assert _jnp.result_type(float) == _jnp.float64, "float64 is not enabled"
"""
CHECKS = {
    "quickstart.ipynb": """
assert res["H_b"] >= 0.0 and res2["H_b"] >= 0.0
assert len(results) == 5
""",
    "exploration.ipynb": """
assert res["H_b"] >= 0.0
assert len(results) == len(phis)
assert set(variants) == {"reference (rho = 1, J = 0.5)", "rho = 2", "J = 1"}
for r in up, down:
    assert np.all(np.isfinite(r["Gamma_s"])) and np.all(np.isfinite(r["H_b"]))
assert np.all(np.diff(up["phi_deg"]) > 0) and np.all(np.diff(down["phi_deg"]) < 0)
""",
    "sensitivity.ipynb": """
# one grain: the simulated gradient is the exact one (closed form) to 1e-6
for f, g in zip(phis1, dv1):
    ex = sensitivity.gradient(ref.replace(phi=np.radians(f)), run1, "v_top", ["phi"],
                              method="closed_form")["grad"]["phi"]
    assert abs(g - ex) <= 1e-6 * abs(ex), (f, g, ex)
assert np.all(np.diff(dv_exact) < 0)  # dv/dphi decreases with phi here
# the pile: every number shown is finite, the estimator has error bars
for k in ("H", "H_err", "dH", "dH_err", "slope", "slope_err"):
    assert np.all(np.isfinite(globals()[k])) and len(globals()[k]) == len(phis), k
assert np.all(dH_err > 0) and all(g["method"] == "fd" for g in grads)
""",
}

TIME = re.compile(r"(?<![\w.])\d+(?:\.\d*)?(?=\s*s\b)")  # "12.3 s": a wall time
NUMBER = re.compile(r"(?<![\w.])[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?(?!\w)")


# ------------------------------------------------------------------------ running

@contextlib.contextmanager
def python_kernel():
    """A ``KernelManager`` for an ipykernel running ``sys.executable`` (its spec in a temporary
    folder, so neither an installed spec nor a user's ``python3`` spec is used)."""
    from jupyter_client.kernelspec import KernelSpecManager
    from jupyter_client.manager import KernelManager

    with tempfile.TemporaryDirectory() as d:
        spec = Path(d) / KERNEL / "kernel.json"
        spec.parent.mkdir()
        spec.write_text(json.dumps({
            "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
            "display_name": f"Python ({sys.executable})", "language": "python"}))
        km = KernelManager(kernel_name=KERNEL,
                           kernel_spec_manager=KernelSpecManager(kernel_dirs=[d], ensure_native_kernel=False))
        try:
            yield km
        finally:  # nbclient leaves a kernel manager it was given running
            if km.has_kernel:
                km.shutdown_kernel(now=True)


def execute(name: str, *, jax_cache: str | os.PathLike | None = None):
    """Run ``notebooks/name`` top to bottom in a fresh kernel, then its check cell; return the
    executed notebook (without the check cell). Raises ``nbclient``'s ``CellExecutionError``
    (with the cell's traceback) on the first error. ``jax_cache``: a folder for JAX's
    persistent compilation cache (``JAX_COMPILATION_CACHE_DIR`` when set wins); None: the
    kernel compiles everything itself (a reader's cold run, compile times included)."""
    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    n = len(nb.cells)
    nb.cells.append(nbformat.v4.new_code_cell(
        COMMON_CHECK.format(executable=sys.executable) + CHECKS[name]))
    env = dict(os.environ)
    env.pop("MPLBACKEND", None)  # the kernel's inline backend: figures as PNG outputs
    if jax_cache is None:
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
    else:
        env.setdefault("JAX_COMPILATION_CACHE_DIR", str(jax_cache))
    with python_kernel() as km:
        client = NotebookClient(nb, km=km, timeout=CELL_TIMEOUT_S, startup_timeout=STARTUP_TIMEOUT_S,
                                allow_errors=False, record_timing=False,
                                resources={"metadata": {"path": str(NOTEBOOKS)}})
        client.execute(env=env)
    del nb.cells[n:]
    return nb


# ------------------------------------------------------------------------ what is stored

def code_cells(nb):
    return [c for c in nb.cells if c.cell_type == "code"]


def source_hash(cell) -> str:
    src = cell.source if isinstance(cell.source, str) else "".join(cell.source)
    return hashlib.sha256(src.encode()).hexdigest()[:16]


def environment() -> dict:
    """What fixes the floating-point operations of a run (besides granjax itself)."""
    import jax
    import jaxlib
    import numpy

    cpu, flags = platform.processor(), ""
    with contextlib.suppress(OSError):
        info = Path("/proc/cpuinfo").read_text()
        model = re.search(r"^model name\s*:\s*(.*)$", info, re.M)
        fl = re.search(r"^flags\s*:\s*(.*)$", info, re.M)
        cpu = model.group(1).strip() if model else cpu
        flags = hashlib.sha256(" ".join(sorted(fl.group(1).split())).encode()).hexdigest()[:12] if fl else ""
    return dict(jax=jax.__version__, jaxlib=jaxlib.__version__, numpy=numpy.__version__,
                machine=platform.machine(), cpu=cpu, cpu_flags=flags)


def coalesced(outputs) -> list:
    """Consecutive stream outputs of the same name merged (their split depends on timing)."""
    out = []
    for o in outputs:
        if o.output_type == "stream" and out and out[-1].output_type == "stream" and out[-1].name == o.name:
            out[-1] = copy.deepcopy(out[-1])
            out[-1].text += o.text
        else:
            out.append(o)
    return out


def for_storage(nb, original_metadata: dict):
    """The executed notebook as stored: no execution timings, no stderr (printed here
    instead: environment noise such as platform warnings), streams merged, and the metadata
    saying what the outputs came from."""
    for i, cell in enumerate(code_cells(nb)):
        cell.metadata.pop("execution", None)
        cell.metadata.pop("ExecuteTime", None)
        for o in cell.outputs:
            if o.output_type == "stream" and o.name == "stderr":
                print(f"  code cell {i} wrote to stderr (not stored):\n    "
                      + o.text.strip().replace("\n", "\n    "), file=sys.stderr)
        cell.outputs = coalesced([o for o in cell.outputs
                                  if not (o.output_type == "stream" and o.name == "stderr")])
    meta = dict(original_metadata)
    meta.pop("granjax", None)
    meta["language_info"] = nb.metadata.get("language_info", meta.get("language_info", {}))
    meta["granjax"] = {"refresh": "python tests/test_notebook.py --refresh", "outputs_from": environment(),
                       "code_sha256": [source_hash(c) for c in code_cells(nb)]}
    nb.metadata = meta
    return nb


def refresh(names=NAMES) -> None:
    """Re-execute each notebook (cold: no shared compilation cache, so the compile times it
    prints are a reader's) and store it with its outputs."""
    import nbformat

    for name in names:
        t0 = time.perf_counter()
        original = nbformat.read(NOTEBOOKS / name, as_version=4).metadata
        nb = for_storage(execute(name), original)
        nbformat.validate(nb)
        nbformat.write(nb, NOTEBOOKS / name)
        print(f"{name}: executed in {time.perf_counter() - t0:.0f} s, outputs stored")


# ------------------------------------------------------------------------ comparing

def texts(cell) -> str:
    """The printed text of a code cell: stdout and text/plain results (not images, not stderr)."""
    parts = []
    for o in cell.outputs:
        if o.output_type == "stream" and o.name == "stdout":
            parts.append(o.text)
        elif o.output_type == "execute_result":
            parts.append(o.data.get("text/plain", "") + "\n")
    return "".join(parts)


def kinds(cell) -> list:
    """The kinds of output of a code cell (stream pieces merged, stderr left out)."""
    out = []
    for o in coalesced([o for o in cell.outputs if not (o.output_type == "stream" and o.name == "stderr")]):
        if o.output_type == "stream":
            out.append(o.name)
        elif o.output_type == "error":
            out.append(f"error {o.ename}")
        else:
            out.append(f"{o.output_type} {' '.join(sorted(o.data))}")
    return out


def normalised(text: str):
    """(text with every number replaced by #, the numbers), wall times masked first."""
    text = TIME.sub("<t>", text)
    return NUMBER.sub("#", text), [float(x) for x in NUMBER.findall(text)]


def masked(text: str) -> str:
    """The text with its wall times masked (for messages)."""
    return TIME.sub("<t>", text)


def close(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=0.5 * 10 ** (1 - SIG_DIGITS), abs_tol=1e-12)


def stored_problems(name: str, nb) -> list[str]:
    """What is wrong with the stored notebook by itself (no run needed)."""
    cells = code_cells(nb)
    meta = nb.metadata.get("granjax", {})
    problems = []
    if "granjax.enable_x64()" not in cells[0].source:
        problems.append("the first code cell does not call granjax.enable_x64()")
    hashes = meta.get("code_sha256")
    if hashes is None:
        problems.append("no granjax.code_sha256 in the metadata: the outputs were not stored by the refresh")
    elif len(hashes) != len(cells):
        problems.append(f"{len(cells)} code cells, {len(hashes)} when the outputs were stored")
    else:
        for i, (c, h) in enumerate(zip(cells, hashes)):
            if source_hash(c) != h:
                problems.append(f"code cell {i} ({c.source.splitlines()[0][:60]!r}) was edited after "
                                "its outputs were stored")
    for i, c in enumerate(cells):
        if c.execution_count != i + 1:
            problems.append(f"code cell {i} is not stored executed (execution_count {c.execution_count})")
        if set(c.metadata) & {"execution", "ExecuteTime"}:
            problems.append(f"code cell {i} carries execution timings in its metadata")
    if not any(o.get("data", {}).get("image/png") for c in cells for o in c.outputs):
        problems.append("no figure (image/png) among the stored outputs")
    return problems


def compare(stored, fresh) -> tuple[list[str], list[str]]:
    """(problems, numbers that differ but were not compared, the environment not being the
    recorded one) between the stored and the freshly executed notebook."""
    recorded = stored.metadata.get("granjax", {}).get("outputs_from")
    same_env = recorded == environment()
    problems, uncompared = [], []
    s_cells, f_cells = code_cells(stored), code_cells(fresh)
    if len(s_cells) != len(f_cells):
        return [f"{len(s_cells)} stored code cells, {len(f_cells)} run"], []
    for i, (s, f) in enumerate(zip(s_cells, f_cells)):
        where = f"code cell {i} ({f.source.splitlines()[0][:50]!r})"
        if kinds(s) != kinds(f):
            problems.append(f"{where}: stored outputs {kinds(s)}, a fresh run gives {kinds(f)}")
        (s_skel, s_num), (f_skel, f_num) = normalised(texts(s)), normalised(texts(f))
        numbers_differ = len(s_num) != len(f_num) or not all(map(close, s_num, f_num))
        if s_skel != f_skel or (numbers_differ and same_env):
            diff = "\n".join(difflib.unified_diff(masked(texts(s)).splitlines(), masked(texts(f)).splitlines(),
                                                  "stored", "fresh run", lineterm="", n=0))
            problems.append(f"{where}: the printed text differs\n{diff}")
        elif numbers_differ:
            uncompared.append(where)
    return problems, uncompared


def message(name: str, problems) -> str:
    return (f"notebooks/{name}: the stored outputs are not current:\n  - " + "\n  - ".join(problems)
            + f"\nRefresh them (re-executes and saves the notebook): {REFRESH.format(name=name)}")


# ------------------------------------------------------------------------ tests

class Runs:
    """The fresh executions of a test session. Without xdist, the notebooks the session selected
    are all started at the first request, ``PARALLEL`` kernels at a time (compiling, most of
    their time, is single-threaded), in the order of ``RUN_ORDER``: the two longest together,
    then quickstart, reusing the programs exploration compiled. Under xdist (which spreads the
    tests over its workers) each test runs its own notebook."""

    def __init__(self, cache, names):
        self.cache, self.names, self.futures, self.pool = cache, names, {}, None

    def get(self, name):
        if os.environ.get("PYTEST_XDIST_WORKER") or PARALLEL < 2:
            return execute(name, jax_cache=self.cache)
        if self.pool is None:
            from concurrent.futures import ThreadPoolExecutor

            self.pool = ThreadPoolExecutor(max_workers=PARALLEL, thread_name_prefix="notebook")
            for n in sorted(self.names, key=RUN_ORDER.index):
                self.futures[n] = self.pool.submit(execute, n, jax_cache=self.cache)
        if name not in self.futures:
            self.futures[name] = self.pool.submit(execute, name, jax_cache=self.cache)
        return self.futures[name].result()

    def close(self):
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)


@pytest.fixture(scope="session")
def runs(request, tmp_path_factory):
    selected = {item.callspec.params["name"] for item in request.session.items
                if getattr(item, "originalname", None) == "test_notebook_runs_and_outputs_are_current"}
    r = Runs(tmp_path_factory.mktemp("jax_compilation_cache"), [n for n in NAMES if n in selected])
    yield r
    r.close()


@pytest.mark.parametrize("name", NAMES)
def test_stored_with_outputs(name):
    """Stored executed, with figures, no timings, float64 first, from the current code cells."""
    import nbformat

    problems = stored_problems(name, nbformat.read(NOTEBOOKS / name, as_version=4))
    assert not problems, message(name, problems)


@pytest.mark.parametrize("name", NAMES)
def test_notebook_runs_and_outputs_are_current(name, runs):
    """Top to bottom in a real kernel without an error, and the stored text is what it prints."""
    import nbformat

    stored = nbformat.read(NOTEBOOKS / name, as_version=4)
    problems, uncompared = compare(stored, runs.get(name))
    assert not problems, message(name, problems)
    if uncompared:
        warnings.warn(f"notebooks/{name}: the numbers printed by {'; '.join(uncompared)} were not compared "
                      f"with the stored ones, stored with {stored.metadata['granjax']['outputs_from']}, "
                      f"run here with {environment()} (a chaotic run agrees only bit for bit); "
                      f"{REFRESH.format(name=name)} stores this machine's", stacklevel=1)


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description="Refresh or check the outputs stored in the notebooks.")
    ap.add_argument("names", nargs="*", default=list(NAMES), help="notebooks (default: all)")
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--refresh", action="store_true", help="re-execute and store the outputs")
    g.add_argument("--check", action="store_true", help="re-execute and compare with the stored outputs")
    a = ap.parse_args()
    names = [Path(n).name if n.endswith(".ipynb") else f"{Path(n).name}.ipynb" for n in a.names]
    if a.refresh:
        refresh(names)
    else:
        import nbformat

        bad = False
        with tempfile.TemporaryDirectory() as cache:
            for name in names:
                stored = nbformat.read(NOTEBOOKS / name, as_version=4)
                problems, uncompared = compare(stored, execute(name, jax_cache=cache))
                problems = stored_problems(name, stored) + problems
                print(message(name, problems) if problems else f"{name}: current" + (
                    f" (numbers not compared, another environment: {'; '.join(uncompared)})" if uncompared else ""))
                bad |= bool(problems)
        sys.exit(1 if bad else 0)
