"""A control law in Python on the Rust controller runtime, launched by ``tightloop run
--controller-cmd``: the report names it, its faults are quoted, its standby takes over."""

import json
import subprocess
import sys
import textwrap
from pathlib import Path

from test_tightloop import ROOT, prefix, program, scenario

EXAMPLE_LAW = ROOT / "examples" / "python" / "law.py"


def run_law(tmp: Path, name: str, cmd: str, *extra: str) -> dict:
    out = tmp / "run"
    done = subprocess.run(
        [program("tightloop"), "run", "--controller-cmd", cmd, "--quiet", "--prefix", prefix(name),
         "--out", str(out), *extra],
        capture_output=True, text=True, timeout=120,
    )
    assert (out / "report.json").exists(), done.stderr
    return json.loads((out / "report.json").read_text())


def test_the_example_law_closes_the_loop_and_the_report_names_it(tmp_path):
    cmd = f"{sys.executable} {EXAMPLE_LAW} --omega 40"
    report = run_law(tmp_path, "law", cmd, "--scenario", str(scenario(tmp_path, duration_s=2.0)))
    assert report["phase"] == "done", report
    assert report["last_k"] == 2000, report
    assert report["law"] == "python-pd-computed-torque", report
    assert report["controller_faults"] == 0, report
    rmse = report["per_case"]["1"]["rmse_settled"][0]
    assert rmse < 0.05, report


RAISING = """
    import sys
    sys.path.insert(0, {example!r})
    import tightloop
    from law import ComputedTorquePd

    class Raising(ComputedTorquePd):
        name = "raising"
        def torque(self, x):
            if x.k == 300:
                return 1 / 0
            return super().torque(x)

    sys.exit(tightloop.run_controller(Raising(40.0), args=sys.argv[1:]))
"""


def test_an_exception_in_torque_is_a_fault_in_the_laws_words(tmp_path):
    script = tmp_path / "raising.py"
    script.write_text(textwrap.dedent(RAISING.format(example=str(EXAMPLE_LAW.parent))))
    report = run_law(tmp_path, "raising", f"{sys.executable} {script}", "--lockstep", "--duration", "0.5")
    assert report["cycles"] == 500, report
    assert report["controller_faults"] == 1, report
    reasons = " ".join(report["verdict_reasons"])
    assert "the controller's first fault, at cycle 300: the law: torque() raised" in reasons, reasons
    assert "ZeroDivisionError" in reasons and "in torque" in reasons, reasons


def test_a_standby_of_the_python_law_takes_a_killed_primary_over(tmp_path):
    cmd = f"{sys.executable} {EXAMPLE_LAW} --omega 40"
    # The takeover after 40 misses in a row, above the host's stalls (which both controllers
    # miss together), so that only the kill makes it.
    report = run_law(tmp_path, "law-standby", cmd, "--scenario", str(scenario(tmp_path, duration_s=3.0)),
                     "--takeover-after", "40", "--drill", "kill-controller@1")
    assert report["trips"] == 0, report
    assert report["standby"]["took_over"] is True, report["standby"]
    kill = next(d for d in report["drills"] if d["kind"] == "kill-controller")
    assert kill["outcome"] == "took_over", kill
    assert report["last_k"] == 3000, report


def test_the_example_law_passes_controller_conformance(tmp_path):
    cmd = f"{sys.executable} {EXAMPLE_LAW} --omega 40"
    done = subprocess.run([program("tightloop"), "conformance", "--controller-cmd", cmd, "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=180)
    report = json.loads((tmp_path / "conformance.json").read_text())
    assert done.returncode == 0, report
    assert report["law"] == "python-pd-computed-torque", report
    assert [c["name"] for c in report["checks"] if c["passed"]] == [
        "comes_up", "answers_every_state", "torques_valid", "fault_in_words", "final_and_release",
        "second_primary_refused", "same_states_same_torques", "deadline", "supervisor_gone"], report
