"""Run the suite's test modules in short-lived processes, a few at a time (``--workers N``).

Why: XLA's CPU backend has crashed (SIGABRT in ``executable.serialize()``, segmentation faults
in ``backend_compile``) in long-lived processes that had compiled the programs of hundreds of
tests, at random tests that pass in a new process (docs/testing.md, "How the suite runs").  A
process per test module holds only that module's programs; programs that several modules
compile come back from the run's persistent compilation cache (tests/conftest.py).

How: the controlling pytest collects and selects as usual (``-k``, ``-m``, node ids), then, in
place of running the items itself, starts one ``python -m pytest`` per module (``--workers``
of them at once, the modules with the most expected work first; modules of less than
BUNDLE_SECONDS of expected work, from tests/data/module_seconds.json, share a process in
bundles of about that much), each given exactly its selected node ids.  A child writes every test report as JSON (pytest's own
``pytest_report_to_serializable``) to a file that the controller reads and replays through
``pytest_runtest_logreport``: the terminal, ``--junitxml`` and the exit status see the
reports as if the tests ran in the controlling process.

A child that dies (a signal, or an exit without reporting every test) is reported plainly: the
test that was running when it died is re-run alone in a new process, and the module's
remaining tests in another.  A test whose re-run passes is reported as passed and named in
the summary ("the process died in ...; passed when re-run in a new process"); one that dies
again fails with the end of the child's output.  Nothing else is re-run.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time
from typing import Dict, List, Optional

import pytest

_CHILD_ENV = "JCCO_TEST_CHILD_REPORTS"      # set in a child: the file its reports go to
_IDS_ENV = "JCCO_TEST_CHILD_IDS"            # set in a child: the file of node ids it runs
_COST = pathlib.Path(__file__).resolve().parent / "data" / "module_seconds.json"   # from a full run's junit xml
BUNDLE_SECONDS = 40.0


def addoption(parser) -> None:
    parser.addoption("--workers", type=int, default=0, metavar="N",
                     help="run the test modules in new processes, N at a time (0: in this process)")


def is_child() -> bool:
    return _CHILD_ENV in os.environ


def active(config) -> bool:
    if is_child() or hasattr(config, "workerinput"):
        return False
    if getattr(config.option, "numprocesses", None):      # xdist asked for explicitly: leave it to xdist
        return False
    if config.option.collectonly:
        return False
    return config.getoption("workers") > 0


# ----------------------------------------------------------------------------- child side


def child_modifyitems(config, items) -> None:
    """Keep exactly the node ids the controller gave, in its order."""
    wanted = pathlib.Path(os.environ[_IDS_ENV]).read_text().split("\n")
    order = {nid: k for k, nid in enumerate(w for w in wanted if w)}
    keep = [it for it in items if it.nodeid in order]
    keep.sort(key=lambda it: order[it.nodeid])
    drop = [it for it in items if it.nodeid not in order]
    if drop:
        config.hook.pytest_deselected(items=drop)
    items[:] = keep


class ChildReporter:
    """Writes each report as one JSON line, flushed at once (a crash loses no finished test)."""

    def __init__(self, config, path: str):
        self.config = config
        self.f = open(path, "a", encoding="utf-8")

    def _write(self, kind: str, data) -> None:
        self.f.write(json.dumps({"kind": kind, "data": data}) + "\n")
        self.f.flush()

    @pytest.hookimpl
    def pytest_runtest_logstart(self, nodeid, location):
        self._write("start", {"nodeid": nodeid, "location": list(location)})

    @pytest.hookimpl
    def pytest_runtest_logreport(self, report):
        self._write("report", self.config.hook.pytest_report_to_serializable(config=self.config, report=report))

    @pytest.hookimpl
    def pytest_runtest_logfinish(self, nodeid, location):
        self._write("finish", {"nodeid": nodeid, "location": list(location)})

    @pytest.hookimpl
    def pytest_collectreport(self, report):
        if report.failed:
            self._write("collect", self.config.hook.pytest_report_to_serializable(config=self.config, report=report))

    @pytest.hookimpl
    def pytest_unconfigure(self, config):
        self.f.close()


# ----------------------------------------------------------------------------- controller side


class _Job:
    def __init__(self, items: list, tmp: pathlib.Path, serial: int, rerun_of: Optional[str] = None):
        self.items, self.rerun_of = items, rerun_of
        self.modules = list(dict.fromkeys(str(it.path) for it in items))
        self.ids = tmp / f"ids-{serial}.txt"
        self.reports = tmp / f"reports-{serial}.jsonl"
        self.log = tmp / f"log-{serial}.txt"
        self.ids.write_text("\n".join(it.nodeid for it in items) + "\n")
        self.reports.write_text("")
        self.offset = 0
        self.started: Optional[str] = None      # node id begun and not finished
        self.done: set = set()
        self.proc: Optional[subprocess.Popen] = None
        self.log_f = None


class Controller:
    def __init__(self, config):
        self.config = config
        self.workers = config.getoption("workers")
        self.tmp = pathlib.Path(tempfile.mkdtemp(prefix="jcco-test-run-"))
        self.serial = 0
        self.recovered: List[str] = []
        self.replayed: set = set()          # (node id, phase) already replayed: a re-run adds no duplicate
        self.started: set = set()
        self.session = None
        self.exit_deaths: List[str] = []

    def _job(self, items, rerun_of=None) -> _Job:
        self.serial += 1
        return _Job(items, self.tmp, self.serial, rerun_of)

    def _start(self, job: _Job) -> None:
        env = dict(os.environ)
        env[_CHILD_ENV] = str(job.reports)
        env[_IDS_ENV] = str(job.ids)
        args = [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-o", "addopts=", "-q",
                "--rootdir", str(self.config.rootpath)]
        if self.config.inipath:
            args += ["-c", str(self.config.inipath)]
        if self.config.option.maxfail:
            args += ["--maxfail", str(self.config.option.maxfail)]
        if self.config.option.markexpr:
            args += ["-m", self.config.option.markexpr]
        args += ["-p", "no:xdist"] if self.config.pluginmanager.has_plugin("xdist") else []
        args += job.modules
        job.log_f = open(job.log, "w")
        job.proc = subprocess.Popen(args, cwd=str(self.config.invocation_params.dir), env=env,
                                    stdout=job.log_f, stderr=subprocess.STDOUT)

    def _drain(self, job: _Job) -> None:
        with open(job.reports, encoding="utf-8") as f:
            f.seek(job.offset)
            while True:
                line = f.readline()
                if not line or not line.endswith("\n"):
                    break
                job.offset = f.tell()
                msg = json.loads(line)
                hook = self.config.hook
                if msg["kind"] == "start":
                    job.started = msg["data"]["nodeid"]
                    if job.started not in self.started:
                        self.started.add(job.started)
                        hook.pytest_runtest_logstart(nodeid=job.started, location=tuple(msg["data"]["location"]))
                elif msg["kind"] == "report":
                    rep = hook.pytest_report_from_serializable(config=self.config, data=msg["data"])
                    if isinstance(rep.longrepr, list):      # a skip's (path, line, reason): JSON made it a list
                        rep.longrepr = tuple(rep.longrepr)
                    if (rep.nodeid, rep.when) in self.replayed:     # the phase passed before the process died
                        continue
                    self.replayed.add((rep.nodeid, rep.when))
                    if job.rerun_of and rep.when == "call" and rep.passed:
                        self.recovered.append(f"{rep.nodeid}: {job.rerun_of}; passed when re-run in a new process")
                    hook.pytest_runtest_logreport(report=rep)
                elif msg["kind"] == "finish":
                    nid = msg["data"]["nodeid"]
                    job.done.add(nid)
                    job.started = None
                    hook.pytest_runtest_logfinish(nodeid=nid, location=tuple(msg["data"]["location"]))
                elif msg["kind"] == "collect":
                    rep = hook.pytest_report_from_serializable(config=self.config, data=msg["data"])
                    hook.pytest_collectreport(report=rep)

    def _tail(self, job: _Job, n: int = 25) -> str:
        """The child's fatal-error report (its innermost frames first), else its last lines."""
        lines = job.log.read_text(errors="replace").splitlines()
        at = [k for k, line in enumerate(lines) if line.startswith("Fatal Python error")]
        return "\n".join(lines[at[-1]:at[-1] + n] if at else lines[-n:])

    def _fail(self, item, text: str) -> None:
        from _pytest.reports import TestReport
        hook = self.config.hook
        hook.pytest_runtest_logstart(nodeid=item.nodeid, location=item.location)
        rep = TestReport(item.nodeid, item.location, {k: 1 for k in item.keywords}, "failed", text, "call")
        hook.pytest_runtest_logreport(report=rep)
        hook.pytest_runtest_logfinish(nodeid=item.nodeid, location=item.location)

    def _finished(self, job: _Job, queue: List[_Job]) -> None:
        self._drain(job)
        job.log_f.close()
        rc = job.proc.returncode
        missing = [it for it in job.items if it.nodeid not in job.done]
        if not missing and rc in (0, 1, 5):
            return
        how = f"signal {-rc}" if rc < 0 else f"exit status {rc}"
        if not missing:                     # every test reported, then the process died (at exit)
            self.session.testsfailed += 1
            self.exit_deaths.append(f"{', '.join(job.modules)}: every test reported, then the process died "
                                    f"({how}); end of its output:\n{self._tail(job)}")
            return
        maxfail = self.config.option.maxfail
        if maxfail and self.session.testsfailed >= maxfail:     # stopped by -x / --maxfail, not a death
            return
        crashed = [it for it in missing if it.nodeid == job.started] or missing[:1]
        rest = [it for it in missing if it not in crashed]
        why = f"the test process died ({how}) in {crashed[0].nodeid}"
        if job.rerun_of is not None and len(job.items) == 1:
            self._fail(crashed[0], f"{why}, and again when re-run alone in a new process; end of its output:\n"
                                   f"{self._tail(job)}")
        else:
            queue.insert(0, self._job(crashed, rerun_of=why))
            self.config.get_terminal_writer().line(f"\n{why}; re-running it alone in a new process")
        if rest:
            queue.insert(0, self._job(rest))

    def run(self, session) -> None:
        self.session = session
        groups: Dict[str, list] = {}
        for it in session.items:
            groups.setdefault(str(it.path), []).append(it)
        cost = json.loads(_COST.read_text()) if _COST.exists() else {}
        root = self.config.rootpath

        def expected(mod: str) -> float:
            rel = os.path.relpath(mod, root)
            return float(cost.get(rel, 20.0)) * len(groups[mod]) / max(1, cost.get(rel + "#count", len(groups[mod])))

        # the modules with the most expected work first; the short ones in bundles of about
        # BUNDLE_SECONDS (a new process costs a few seconds: importing jax, collecting)
        queue, bundle, held = [], [], 0.0
        for m in sorted(groups, key=expected, reverse=True):
            if expected(m) >= BUNDLE_SECONDS:
                queue.append(self._job(groups[m]))
                continue
            bundle += groups[m]
            held += expected(m)
            if held >= BUNDLE_SECONDS:
                queue.append(self._job(bundle))
                bundle, held = [], 0.0
        if bundle:
            queue.append(self._job(bundle))
        running: List[_Job] = []
        while queue or running:
            while queue and len(running) < self.workers:
                job = queue.pop(0)
                self._start(job)
                running.append(job)
            time.sleep(0.2)
            for job in list(running):
                self._drain(job)
                if job.proc.poll() is not None:
                    running.remove(job)
                    self._finished(job, queue)
            if session.shouldfail or session.shouldstop:
                for job in running:
                    job.proc.kill()
                    job.proc.wait()
                    self._drain(job)
                break

    def summary(self, terminalreporter) -> None:
        if self.exit_deaths:
            terminalreporter.section("test processes that died after their tests (counted as a failure)")
            for line in self.exit_deaths:
                terminalreporter.line(line)
        if self.recovered:
            terminalreporter.section("test processes that died and were re-run (docs/testing.md)")
            for line in self.recovered:
                terminalreporter.line(line)
