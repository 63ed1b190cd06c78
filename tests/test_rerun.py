"""Rerun logging: the recording read back from an .rrd, the CLI flags, the no-display fallback."""

import json
import subprocess
import sys
from pathlib import Path

import _run
import montecarlo
import numpy as np
import pytest
from cli_helpers import ROOT, cli_env, run_main

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

import sandwich_jax as sj  # noqa: E402
from sandwich_jax import rerun_log  # noqa: E402


@pytest.fixture(scope="module")
def report():
    return sj.run_montecarlo(
        sj.paper_scenario("backlash"), 64, t_final=0.5, recording=sj.Recording(traces=2)
    )  # the programs of the CLI tests


def _read(path):
    rows, values, times = {}, {}, {}
    reader = RrdReader(path)
    for ch in reader.stream():
        if ch.is_static:
            continue
        batch = ch.to_record_batch()
        rows[ch.entity_path] = rows.get(ch.entity_path, 0) + ch.num_rows
        if "Scalars:scalars" in batch.schema.names:
            values.setdefault(ch.entity_path, []).extend(batch.column("Scalars:scalars").to_pylist())
            times.setdefault(ch.entity_path, []).extend(batch.column("time").cast("int64").to_pylist())
    return reader, rows, values, times


def test_a_logged_report_reads_back_with_its_entities_values_and_blueprint(report, tmp_path):
    path = tmp_path / "run.rrd"
    rec = rr.RecordingStream("test")
    rec.save(path, default_blueprint=rerun_log.blueprint(report.scenario))
    rerun_log.log_report(report, rec)
    rec.flush()
    rec.disconnect()
    reader, rows, values, times = _read(path)
    tr = report.traces
    T, k = tr.t.size, len(tr.labels)
    expected = {f"/backlash/traces/{s}" for s in ("x1", "x2", "s", "eps1", "minus_eps2", "v", "u")}
    expected |= {f"/backlash/envelope/{s}" for s in ("x1", "x2", "s", "v", "u")} | {"/backlash/phase/now"}
    assert expected <= set(rows), expected - set(rows)
    for name in ("x1", "s", "eps1", "v", "u"):
        assert rows[f"/backlash/traces/{name}"] == T
    assert rows["/backlash/envelope/s"] == report.envelope.t.size
    # Values: one row per time, one series per traced draw, equal to the traces.
    got_s = np.array(values["/backlash/traces/s"])
    order = np.argsort(times["/backlash/traces/s"], kind="stable")
    np.testing.assert_allclose(got_s[order], tr.signals["s"].T, rtol=1e-6)
    assert got_s.shape == (T, k)
    got_x2 = np.array(values["/backlash/traces/x2"])[np.argsort(times["/backlash/traces/x2"], kind="stable")]
    np.testing.assert_allclose(got_x2, tr.signals["x"][:, :, 1].T, rtol=1e-6)
    got_t = np.sort(times["/backlash/traces/s"]) / 1e9
    np.testing.assert_allclose(got_t, tr.t, atol=1e-9)
    band = np.array(values["/backlash/envelope/s"])
    assert band.shape == (report.envelope.t.size, 5)
    # The blueprint travels in the file.
    (bp,) = reader.blueprints()
    paths = {ch.entity_path for ch in reader.stream(store=bp)}
    assert "/viewport" in paths and sum(p.startswith("/view/") for p in paths) >= 5
    static = {ch.entity_path for ch in reader.stream() if ch.is_static}
    assert {"/backlash/summary", "/backlash/phase/trajectories"} <= static


def _cli(capsys, *args):
    """The CLI in this process, with the settings (and so the compiled programs) of test_cli.py."""
    return run_main(montecarlo.main, "--n", 64, "--t-final", 0.5, "--chunk-size", 64, "--traces", 2, "--no-figures", *args, capsys=capsys)


def test_cli_rerun_save_writes_a_file_that_rerun_verifies(tmp_path, capsys):
    code, _, stderr = _cli(capsys, "--actuator", "deadzone", "--out", tmp_path, "--rerun-save", tmp_path / "rec.rrd")
    assert code == 0, stderr
    rerun_cli = Path(sys.executable).parent / "rerun"
    verify = subprocess.run([str(rerun_cli), "rrd", "verify", str(tmp_path / "rec.rrd")], capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0, verify.stdout + verify.stderr
    _, rows, _, _ = _read(tmp_path / "rec.rrd")
    assert "/deadzone/traces/s" in rows


def test_cli_rerun_with_a_stale_display_falls_back_to_a_file(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setenv("DISPLAY", ":987")  # no X server answers there
    code, _, stderr = _cli(capsys, "--actuator", "backlash", "--out", tmp_path, "--rerun")
    assert code == 0, stderr
    path = tmp_path / "backlash" / "run.rrd"
    assert path.exists() and f"the display ':987' does not answer (a stale DISPLAY?): saved {path} instead" in stderr
    assert "Traceback" not in stderr
    _, rows, _, _ = _read(path)
    assert rows["/backlash/traces/s"] == 500  # nothing lost: every sample of t_final / dt
    assert "run.rrd" in json.loads((tmp_path / "backlash" / "summary.json").read_text())["files"]


def test_display_problem_names_a_missing_display(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert _run.display_problem() == "no display (DISPLAY and WAYLAND_DISPLAY are unset)"
    monkeypatch.setenv("DISPLAY", "localhost:987.0")  # TCP port 6987: nothing listens
    assert "does not answer" in _run.display_problem()


def test_only_rerun_log_imports_rerun_and_the_cli_imports_it_only_for_a_rerun_flag():
    """The fast twin of the next test: a static check of every import of rerun."""
    import ast

    for path in [*sorted((ROOT / "sandwich_jax").glob("*.py")), ROOT / "experiments" / "montecarlo.py"]:
        tree = ast.parse(path.read_text())
        top = [n for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))]
        names = [a.name for n in top for a in n.names] + [n.module or "" for n in top if isinstance(n, ast.ImportFrom)]
        if path.name != "rerun_log.py":
            assert not any(m.split(".")[0] == "rerun" or m.endswith("rerun_log") for m in names), f"{path} imports rerun at the top"


@pytest.mark.slow
def test_rerun_is_not_imported_without_the_flags(tmp_path):
    code = (
        "import sys, runpy\n"
        "sys.path.insert(0, 'experiments')\n"  # as running the script does: its folder first
        f"sys.argv = ['montecarlo.py', '--n', '32', '--t-final', '0.1', '--traces', '0', '--no-figures', '--out', {str(tmp_path)!r}]\n"
        "try:\n    runpy.run_path('experiments/montecarlo.py', run_name='__main__')\nexcept SystemExit:\n    pass\n"
        "assert 'rerun' not in sys.modules, 'rerun was imported'\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT, env=cli_env())
    assert res.returncode == 0, res.stderr
