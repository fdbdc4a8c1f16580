"""The Python package end to end, through the real processes: the installed `tightloop`
command, a plant written in Python on the Rust runtime, and runs read back as arrays.

These run real-time loops: one at a time (pytest's default), each on its own prefix."""

import json
import os
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

import tightloop

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE_PLANT = ROOT / "examples" / "python" / "plant.py"


def scripts_dir() -> Path:
    return Path(sys.executable).parent


def program(name: str) -> str:
    path = scripts_dir() / name
    assert path.exists(), f"{path}: pip did not install the {name} command"
    return str(path)


def prefix(name: str) -> str:
    return f"tl-py-{os.getpid()}-{name}"


def scenario(tmp: Path, duration_s: float = 2.0, trip_after_misses: int = 1000) -> Path:
    """The default scenario, shorter, and with a trip rule the host's own stalls cannot meet
    (these tests are of the package, not of the host)."""
    text = (ROOT / "config" / "scenarios" / "default.toml").read_text()
    for old, new in [
        ("duration_s = 10.0", f"duration_s = {duration_s}"),
        ("trip_after_misses = 20", f"trip_after_misses = {trip_after_misses}"),
    ]:
        assert old in text
        text = text.replace(old, new)
    # The case switch at 5 s would lie beyond a short run.
    text = text.split("[[schedule]]")[0]
    path = tmp / "scenario.toml"
    path.write_text(text)
    return path


def supervise(tmp: Path, name: str, *extra: str) -> subprocess.Popen:
    """`tightloop run` of the short scenario with an external plant on its own prefix; its
    output goes to files (a pipe nobody reads could fill and stall it)."""
    return subprocess.Popen(
        [program("tightloop"), "run", "--plant", "external", "--scenario", str(scenario(tmp)), "--quiet",
         "--prefix", prefix(name), "--out", str(tmp / "run"), *extra],
        stdout=open(tmp / "supervisor.out", "w"),
        stderr=open(tmp / "supervisor.err", "w"),
    )


def read_report(run: Path) -> dict:
    return json.loads((run / "report.json").read_text())


def test_the_package_imports_and_its_commands_are_the_programs():
    assert tightloop.CONTRACT_VERSION == 3
    for name, word in [("tightloop", "conformance"), ("tightloop-plant", "--pacing"), ("tightloop-controller", "--wait")]:
        out = subprocess.run([program(name), "--help"], capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        assert word in out.stdout, out.stdout
    bad = subprocess.run([program("tightloop"), "run", "--rate", "nope"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--rate" in bad.stderr, bad.stderr


def test_the_example_plant_passes_conformance(tmp_path):
    out = tmp_path / "conformance"
    cmd = f"{sys.executable} {EXAMPLE_PLANT} --prefix {{prefix}}"
    done = subprocess.run(
        [program("tightloop"), "conformance", "--plant-cmd", cmd, "--out", str(out)],
        capture_output=True, text=True, timeout=300,
    )
    result = json.loads((out / "conformance.json").read_text())
    failed = [c for c in result["checks"] if not c["passed"]]
    assert done.returncode == 0 and not failed, (failed, done.stdout, done.stderr)
    assert len(result["checks"]) == 13


@pytest.fixture(scope="module")
def simulated_run(tmp_path_factory):
    """A supervised run of the simulator launched by the pip-installed `tightloop`."""
    tmp = tmp_path_factory.mktemp("sim")
    run = tmp / "run"
    done = subprocess.run(
        [program("tightloop"), "run", "--scenario", str(scenario(tmp)), "--quiet", "--prefix", prefix("sim"),
         "--out", str(run)],
        capture_output=True, text=True, timeout=300,
    )
    assert done.returncode in (0, 2), done.stderr
    return run


def test_open_run_agrees_with_report_json(simulated_run):
    report = read_report(simulated_run)
    run = tightloop.open_run(simulated_run)
    assert run.report["cycles"] == report["cycles"] == 2000
    assert run.report["verdict"] == report["verdict"]
    summary = run.summary()
    for count in ["cycles", "answered_on_time", "answered_late", "unanswered", "rejected", "skipped_cycles",
                  "lost_cycles", "deadline_misses"]:
        assert summary[count] == report[count], count
    for timing in ["jitter_ns", "latency_ns"]:
        mine, theirs = summary[timing], report[timing]
        assert mine["count"] == theirs["count"], timing
        for p in ["p50", "p90", "p99", "p999", "max"]:
            # The report's histograms keep 3 significant digits.
            assert abs(mine[p] - theirs[p]) <= 1e-3 * theirs[p] + 1, (timing, p, mine[p], theirs[p])
    for case, indices in report["per_case"].items():
        assert summary["rmse"][case] == pytest.approx(indices["rmse"], rel=1e-9), case
    # The arrays are the recording's: every cycle's state, each answered by the controller.
    assert run.state["k"].min() == 0 and run.state["k"].max() == 2000
    assert len(run.telemetry) >= report["answered_on_time"]
    assert len(run.host) > 0 and len(run.events) > 0
    assert set(np.unique(run.outcomes["outcome"].astype(str))) <= {"on_time", "late", "unanswered", "rejected",
                                                                     "skipped", "lost"}
    frame = run.frame("trace")
    assert list(frame.columns[:4]) == ["k", "t", "q1", "q2"] and len(frame) == len(run.trace)


def test_a_stream_in_small_batches_is_the_whole_array(simulated_run):
    run = tightloop.open_run(simulated_run)
    batches = list(run.batches("state", rows=300))
    assert len(batches) > 5 and all(len(b) <= 300 for b in batches)
    # Bytes, not values: NaN (an uncertainty not yet known) equals itself there.
    assert np.concatenate(batches).tobytes() == run.state.tobytes()
    outcomes = np.concatenate(list(run.batches("outcomes", rows=300)))
    assert len(outcomes) == len(run.outcomes) and (outcomes == run.outcomes).all()


def test_a_truncated_recording_is_read_as_far_as_it_goes(simulated_run, tmp_path):
    cut = tmp_path / "cut"
    cut.mkdir()
    data = (simulated_run / "run.mcap").read_bytes()
    (cut / "run.mcap").write_bytes(data[: len(data) // 2])
    run = tightloop.open_run(cut)
    assert run.report["recording"]["truncated"] is True, run.report["recording"]
    whole = tightloop.open_run(simulated_run)
    assert 0 < len(run.state) < len(whole.state)
    assert run.state.tobytes() == whole.state[: len(run.state)].tobytes()


def test_the_examples_run_on_a_real_run(simulated_run, tmp_path):
    done = subprocess.run([sys.executable, str(EXAMPLE_PLANT.parent / "plot_run.py"), str(simulated_run)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert (simulated_run / "python-errors.png").stat().st_size > 10_000
    # The notebook's code cells, in order, as a script (headless).
    notebook = json.loads((EXAMPLE_PLANT.parent / "run.ipynb").read_text())
    code = "\n".join("".join(c["source"]) for c in notebook["cells"] if c["cell_type"] == "code")
    script = tmp_path / "notebook.py"
    script.write_text("import matplotlib\nmatplotlib.use('Agg')\n" + code + "\nprint('NOTEBOOK DONE')\n")
    env = dict(os.environ, TIGHTLOOP_RUN=str(simulated_run))
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120, env=env)
    assert done.returncode == 0 and "NOTEBOOK DONE" in done.stdout, done.stderr


def test_open_run_names_what_is_wrong():
    with pytest.raises(FileNotFoundError, match="no such run folder"):
        tightloop.open_run("/nonexistent/run")
    with pytest.raises(FileNotFoundError, match="no run.mcap"):
        tightloop.open_run(ROOT)
    with pytest.raises(ValueError, match="no 'torques' in a run"):
        next(tightloop.Run.__new__(tightloop.Run).batches("torques"))


def plant_script(tmp: Path, *parts: str) -> Path:
    path = tmp / "plant.py"
    path.write_text("".join(textwrap.dedent(part) for part in parts))
    return path


def run_plant_beside(tmp: Path, name: str, body: str):
    """A supervisor waiting for an external plant, and the Python plant `body` as that plant:
    the plant's exit status, its stdout, the report."""
    sup = supervise(tmp, name)
    plant = subprocess.run(
        [sys.executable, str(plant_script(tmp, body)), "--prefix", prefix(name), "--start-timeout", "60"],
        capture_output=True, text=True, timeout=300,
    )
    sup.wait(timeout=120)
    return plant, read_report(tmp / "run")


FAULTY = """
    import sys
    sys.path.insert(0, {example!r})
    from plant import Rotors
    import tightloop

    class Faulty(Rotors):
        calls = 0
        def write(self, tau):
            Faulty.calls += 1
            if Faulty.calls == 300:
                1 / 0
            super().write(tau)
        def safe_stop(self):
            with open({stops!r}, "a") as f:
                f.write("stop\\n")

    outcome = tightloop.run_driver(Faulty(), args=sys.argv[1:])
    print("OUTCOME", outcome.exit_code, outcome.fault is not None and "ZeroDivisionError" in outcome.fault)
    sys.exit(outcome.exit_code)
"""


def test_an_exception_in_write_stops_safely_and_the_report_has_its_traceback(tmp_path):
    stops = tmp_path / "stops"
    body = FAULTY.format(example=str(EXAMPLE_PLANT.parent), stops=str(stops))
    plant, report = run_plant_beside(tmp_path, "fault", body)
    assert plant.returncode == 3, plant.stderr
    assert "OUTCOME 3 True" in plant.stdout, plant.stdout
    assert stops.read_text() == "stop\n", "safe_stop exactly once"
    reasons = " ".join(report["verdict_reasons"])
    assert report["verdict"] == "fail"
    assert "the plant faulted at cycle" in reasons, reasons
    assert "ZeroDivisionError" in reasons and "in write" in reasons, reasons
    assert "contract violation" not in reasons, reasons


SLOW = """
    import sys, time
    sys.path.insert(0, {example!r})
    from plant import Rotors
    import tightloop

    class Slow(Rotors):
        calls = 0
        def write(self, tau):
            Slow.calls += 1
            if Slow.calls == 1000:
                time.sleep(0.05)
            super().write(tau)

    sys.exit(tightloop.run_driver(Slow(), args=sys.argv[1:]).exit_code)
"""


def test_a_driver_callback_that_sleeps_50_ms_is_the_evidence_for_its_episode(tmp_path):
    body = SLOW.format(example=str(EXAMPLE_PLANT.parent))
    plant, report = run_plant_beside(tmp_path, "slow", body)
    assert plant.returncode in (0, 2), plant.stderr
    episodes = [e for e in report["episodes"] if e["explanation"] == "driver_callback"]
    assert episodes, report["episodes"]
    # The 50 ms write swallowed about 50 periods of 1 ms: the plant skipped them.
    skipped = sum(e["cycles"] for e in episodes if e["cause"] == "plant_stall" and e["skipped"])
    assert 40 <= skipped <= 60, episodes
    assert report["misses_by_explanation"]["driver_callback"] >= 40, report["misses_by_explanation"]


# A device that stays where it is: a driver for the tests that are not about motion.
STILL = """
    import os, signal, sys, time
    import tightloop

    class Still(tightloop.Driver):
        def read(self):
            return (0.0, 0.0), (0.0, 0.0)
        def write(self, tau):
            pass
        def safe_stop(self):
            pass
"""

REFUSING = STILL + """
    class Picky(Still):
        def configure(self, session):
            raise tightloop.Refused(f"this arm runs at 500 Hz, not {session['rate_hz']:.0f}")

    outcome = tightloop.run_driver(Picky(), args=sys.argv[1:])
    print("ERROR", outcome.error)
    sys.exit(outcome.exit_code)
"""


def test_a_refusal_reaches_the_report_in_the_drivers_words(tmp_path):
    plant, report = run_plant_beside(tmp_path, "refuse", REFUSING)
    assert plant.returncode == 1, plant.stderr
    assert "this arm runs at 500 Hz, not 1000" in plant.stdout
    assert "this arm runs at 500 Hz, not 1000" in " ".join(report["verdict_reasons"]), report["verdict_reasons"]
    assert not (tmp_path / "run" / "run.mcap").exists(), "a run refused before its loop records nothing"


def test_a_table_with_no_rows_still_has_its_columns(tmp_path):
    (tmp_path / "outcomes.csv").write_text("k,outcome,cause,lateness_ns\n")
    batches = [tightloop._structured(b) for b in tightloop._native.Table(tmp_path / "outcomes.csv", 10)]
    assert len(batches) == 1 and len(batches[0]) == 0
    assert batches[0].dtype.names == ("k", "outcome", "cause", "lateness_ns")


def test_bad_arguments_and_a_wrong_driver_are_named():
    class Nothing(tightloop.Driver):
        pass

    with pytest.raises(ValueError, match="--core"):
        tightloop.run_driver(Nothing(), args=["--core", "x"])
    with pytest.raises(TypeError, match="tightloop.Driver"):
        tightloop.run_driver(object())
    with pytest.raises(TypeError, match="Pacing"):
        tightloop.run_driver(Nothing(), pacing="spin")


def test_keyboard_interrupt_works_again_after_a_run(tmp_path):
    """The runtime takes SIGINT to stop safely; Python's own handling is back afterwards."""
    body = """
        # No supervisor: the run ends with an error after its start timeout.
        outcome = tightloop.run_driver(Still(), args=sys.argv[1:])
        assert outcome.exit_code == 1 and "session" in outcome.error, outcome
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(5)
        except KeyboardInterrupt:
            print("KEYBOARD INTERRUPT")
    """
    done = subprocess.run(
        [sys.executable, str(plant_script(tmp_path, STILL, body)), "--prefix", prefix("sigint"), "--start-timeout", "0.5"],
        capture_output=True, text=True, timeout=60,
    )
    assert "KEYBOARD INTERRUPT" in done.stdout, (done.stdout, done.stderr)
