"""Test tiers and their durations.

Two tiers: ``python3 -m pytest -m "not slow"`` is what every edit runs (no child
process, at most the unguided path loop compiled); the full suite (``python3 -m pytest``,
what ``.ci/run`` runs) adds the tests marked ``slow``: those that start a child process,
train to a threshold, run a benchmark command, an example, several ranks, a time budget,
or a guided path loop's first compile. In the fast tier a test that starts a child
process or compiles a guided path loop without the marker fails, naming the marker.

``--durations-json PATH`` writes the run's durations (total, slowest 20, numba's compile
seconds, per test and in all) to PATH: ``benchmarks/test_durations.json`` holds the
committed figures the README quotes.
"""

import json
import multiprocessing.process
import os
import platform
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest
import torch

warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta state")

SLOW = "slow"


def pytest_addoption(parser):
    parser.addoption(
        "--durations-json",
        default=None,
        metavar="PATH",
        help="write the run's durations (total, slowest 20, numba compile seconds) as JSON to PATH",
    )


def pytest_configure(config):
    config.addinivalue_line(
        "markers",
        f"{SLOW}: starts a child process, trains to a threshold, runs a benchmark command, an example, "
        "several ranks, a time budget or a guided path loop's first compile (left out by -m 'not slow')",
    )
    config._tiers = _Tiers(fast=(config.option.markexpr or "").replace(" ", "") == "notslow")
    config.pluginmanager.register(config._tiers, "mcnn-tiers")


class _Tiers:
    """Per test: wall seconds, numba compile seconds, child processes started, the guided
    path loops compiled; the fast tier's guard; the durations JSON."""

    def __init__(self, fast: bool):
        self.fast = fast
        self.tests: dict = {}
        self.current = None
        self.t0 = time.perf_counter()
        self._install_probes()

    def _install_probes(self) -> None:
        tiers = self
        popen_init = subprocess.Popen.__init__
        process_start = multiprocessing.process.BaseProcess.start

        def counting_popen(self, *args, **kwargs):
            tiers._count("children")
            popen_init(self, *args, **kwargs)

        def counting_start(self):
            tiers._count("children")
            process_start(self)

        subprocess.Popen.__init__ = counting_popen
        multiprocessing.process.BaseProcess.start = counting_start
        from numba.core import event

        class CompileListener(event.Listener):  # numba:compile fires on a compile, not a cache load
            depth, started = 0, 0.0

            def on_start(self, ev):
                if self.depth == 0:
                    self.started = time.perf_counter()
                self.depth += 1
                dispatcher = ev.data.get("dispatcher")
                if tiers._guided_loop(dispatcher):
                    tiers._count("guided_compiles")

            def on_end(self, ev):
                self.depth -= 1
                if self.depth == 0:
                    tiers._count("compile_seconds", time.perf_counter() - self.started)

        event.register("numba:compile", CompileListener())

    @staticmethod
    def _guided_loop(dispatcher) -> bool:
        tracer = sys.modules.get("rendering.tracer.pathtracer_numba")
        if tracer is None or dispatcher is None:
            return False
        return any(loop is dispatcher and kind != 0 for kind, loop in tracer._PATH_LOOPS.items())

    def _count(self, key: str, amount=1) -> None:
        if self.current is not None:
            self.current[key] = self.current.get(key, 0) + amount

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(self, item, nextitem):
        self.current = self.tests.setdefault(item.nodeid, {"slow": item.get_closest_marker(SLOW) is not None})
        t = time.perf_counter()
        yield
        self.current["seconds"] = time.perf_counter() - t
        self.current = None

    @staticmethod
    def _guided_kinds_called() -> set:
        tracer = sys.modules.get("rendering.tracer.pathtracer_numba")
        return {kind for kind in tracer._compile_seconds if kind != 0} if tracer is not None else set()

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_setup(self, item):
        called = self._guided_kinds_called()
        yield
        self._count("guided_calls", len(self._guided_kinds_called() - called))

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_call(self, item):
        called = self._guided_kinds_called()
        yield
        self._count("guided_calls", len(self._guided_kinds_called() - called))  # a compile on a fresh machine
        record = self.tests.get(item.nodeid, {})
        if self.fast and not record.get("slow"):
            what = [
                f"started {record['children']} child process(es)" if record.get("children") else "",
                "called a guided path loop first (it compiles on a fresh machine)"
                if record.get("guided_compiles") or record.get("guided_calls")
                else "",
            ]
            what = " and ".join(w for w in what if w)
            if what:
                pytest.fail(f"{item.nodeid} {what}: mark it @pytest.mark.{SLOW} (the fast tier has neither)")

    def pytest_sessionfinish(self, session):
        if os.environ.get("MCNN_TIERS_DUMP"):  # every test's record, for choosing the markers
            Path(os.environ["MCNN_TIERS_DUMP"]).write_text(json.dumps(self.tests, indent=1))
        path = session.config.getoption("--durations-json")
        if not path or not self.tests:
            return
        ran = {k: v for k, v in self.tests.items() if "seconds" in v}
        slowest = sorted(ran.items(), key=lambda kv: -kv[1]["seconds"])[:20]
        result = {
            "command": "python3 -m pytest " + " ".join(session.config.invocation_params.args),
            "total_seconds": round(time.perf_counter() - self.t0, 1),
            "tests": len(ran),
            "test_seconds": round(sum(v["seconds"] for v in ran.values()), 1),
            "compile_seconds": round(sum(v.get("compile_seconds", 0) for v in ran.values()), 1),
            "children": sum(v.get("children", 0) for v in ran.values()),
            "slowest": [
                {
                    "test": name,
                    "seconds": round(v["seconds"], 2),
                    "compile_seconds": round(v.get("compile_seconds", 0), 2),
                }
                for name, v in slowest
            ],
            "machine": {
                "cpu": _cpu_model(),
                "cores": os.cpu_count(),
                "python": platform.python_version(),
                "torch": torch.__version__,
            },
            "date": time.strftime("%Y-%m-%d", time.gmtime()),
        }
        from mcnn.files import atomic_write_json

        path = Path(path)  # one entry per tier: the fast tier's run keeps the full suite's, and back
        try:
            tiers = json.loads(path.read_text()) if path.is_file() else {}
        except ValueError:
            tiers = {}
        whole = list(session.config.args) == list(session.config.getini("testpaths"))  # no files named
        tier = "fast" if self.fast else "full" if whole and not session.config.option.markexpr else "partial"
        tiers[tier] = result
        atomic_write_json(tiers, path)


def _cpu_model() -> str:
    from mcnn.cpu import cpu_isa

    info = cpu_isa()
    return f"{info.get('cpu_model', '?')} ({', '.join(info.get('isa', []))})" if info else platform.machine()


@pytest.fixture(autouse=True)
def _deterministic_threads():
    torch.manual_seed(0)
    yield
