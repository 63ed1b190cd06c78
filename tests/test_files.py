"""What a run writes, when the disk is full and when its files are damaged: one line naming the
file and what to do, nothing saved is lost, and the disk projection covers what is written."""

import errno
import json
import os
from pathlib import Path

import montecarlo as mc
import numpy as np
import pytest
from cli_helpers import run_main

import sandwich_jax as sj
from sandwich_jax._cost import FILES_DISK_BYTES
from sandwich_jax.results import write_run

DEADZONE = ["--actuator", "deadzone", "--t-final", 0.5, "--chunk-size", 64, "--traces", 0]


def _full_disk_after(monkeypatch, writer, calls: int):
    """``writer`` (np.savez, np.savez_compressed or Figure.savefig) raises ENOSPC from its call ``calls + 1`` on."""
    owner, name = writer
    real, count = getattr(owner, name), [0]

    def write(*args, **kwargs):
        count[0] += 1
        if count[0] > calls:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(*args, **kwargs)

    monkeypatch.setattr(owner, name, write)


def test_the_disk_projection_covers_what_a_run_writes(tmp_path):
    """Measured at chunks of 64 (1.1 kB per draw with the envelope statistics of each chunk)."""
    n, chunk = 1024, 64
    for act in ("backlash", "deadzone"):
        partial, out = tmp_path / act / "partial", tmp_path / act / "out"
        r = sj.run_montecarlo(
            sj.paper_scenario(act), n, t_final=0.5, chunk_size=chunk, recording=sj.Recording(traces=0, worst=0), checkpoint_dir=partial
        )
        write_run(r, out)
        written = sum(p.stat().st_size for folder in (partial, out) for p in folder.iterdir())
        projected = sj.projected_cost(n, chunk, 500, 1, "float32", 2, 1)["disk"]
        assert written <= projected <= 1.5 * written + FILES_DISK_BYTES, (written, projected)


def test_a_full_disk_while_saving_a_chunk_or_draws_npz_is_one_line_and_keeps_the_saved_chunks(tmp_path, capsys, monkeypatch):
    args = ["--n", 256, *DEADZONE, "--no-figures", "--out", tmp_path]
    partial = tmp_path / "deadzone" / "partial"
    with monkeypatch.context() as m:
        _full_disk_after(m, (np, "savez"), 2)  # the third chunk does not fit
        code, _, err = run_main(mc.main, *args, capsys=capsys)
    assert code == 1 and "Traceback" not in err, err
    assert err.splitlines()[-1] == (
        f"montecarlo.py: error: could not write {partial / 'chunk_0000000128.npz'} (No space left on device) during deadzone: "
        f"simulation: free some space there or choose another --out, then rerun the same command; 2 finished chunks kept in {partial}"
    ), err
    assert sorted(p.name for p in partial.iterdir()) == ["chunk_0000000000.npz", "chunk_0000000064.npz", "fingerprint.json"]
    with monkeypatch.context() as m:
        _full_disk_after(m, (np, "savez_compressed"), 0)  # every chunk fits, draws.npz does not
        code, _, err = run_main(mc.main, *args, capsys=capsys)
    assert code == 1 and "(2 of 4 chunks resumed)" not in err and "Traceback" not in err, err
    last = err.splitlines()[-1]
    assert f"could not write {tmp_path / 'deadzone' / 'draws.npz'} (No space left on device) during deadzone: writing results" in last
    assert last.endswith(f"4 finished chunks kept in {partial}"), last
    code, _, err = run_main(mc.main, *args, capsys=capsys)
    assert code == 0 and "(4 of 4 chunks resumed)" in err, err


def test_figures_that_do_not_fit_are_one_line_and_the_results_are_complete(tmp_path, capsys, monkeypatch):
    from matplotlib.figure import Figure

    _full_disk_after(monkeypatch, (Figure, "savefig"), 0)
    code, _, err = run_main(mc.main, "--n", 64, *DEADZONE, "--out", tmp_path, capsys=capsys)
    assert code == 0 and "UserWarning" not in err and "Traceback" not in err, err
    lines = [line for line in err.splitlines() if "figures not written" in line]
    assert len(lines) == 1 and lines[0].startswith("montecarlo.py: warning: 4 of 4 figures not written in "), err
    assert "(No space left on device)" in lines[0] and "the results are complete without them" in lines[0]
    assert {"summary.json", "draws.npz", "report.md"} <= {p.name for p in (tmp_path / "deadzone").iterdir()}
    monkeypatch.undo()
    code, _, err = run_main(mc.main, "--n", 64, *DEADZONE, "--out", tmp_path, capsys=capsys)
    assert code == 0 and "finished earlier" not in err and (tmp_path / "deadzone" / "sliding_band.png").exists(), err


def test_a_full_disk_at_the_summary_leaves_a_run_that_loads_or_none_and_the_rerun_completes_it(tmp_path, capsys, monkeypatch):
    """The results go first: draws.npz, then a summary.json marked incomplete, then the figures,
    report.md and the final summary.json. Where the final one does not fit, the folder loads (its
    results are all there) and is not reused as finished; where the first does not, load_report
    names the folder as holding no finished run."""
    from matplotlib.figure import Figure

    import sandwich_jax._io as io
    from sandwich_jax.results import load_report

    def summaries_fit(m, k: int):
        real, count = io.atomic_write_text, [0]

        def write(path, text):
            if Path(path).name == "summary.json":
                count[0] += 1
                if count[0] > k:
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
            return real(path, text)

        m.setattr(io, "atomic_write_text", write)

    args, folder = ["--n", 64, *DEADZONE, "--out", tmp_path], tmp_path / "deadzone"
    for k in (0, 1):
        with monkeypatch.context() as m:
            _full_disk_after(m, (Figure, "savefig"), 0)
            summaries_fit(m, k)
            code, _, err = run_main(mc.main, *args, "--yes", capsys=capsys)
        assert code == 1 and "Traceback" not in err, err
        assert f"could not write {folder / 'summary.json'} (No space left on device) during deadzone: writing results" in err, err
        if k == 0:  # not even the first summary: no finished run, and the results are not said to be complete
            assert "the results are complete without them" not in err, err
            with pytest.raises(ValueError, match=r"holds no finished run: summary.json is missing"):
                load_report(folder)
        else:
            assert "the results are complete without them" in err, err
            loaded = load_report(folder, traces=False)
            assert loaded.n == 64 and json.loads((folder / "summary.json").read_text())["incomplete"]
    code, _, err = run_main(mc.main, *args, capsys=capsys)  # the disk freed: the same command completes the folder
    assert code == 0 and "finished earlier" not in err, err
    summary = json.loads((folder / "summary.json").read_text())
    assert "incomplete" not in summary and {"sliding_band.png", "report.md"} <= set(summary["files"])
    np.testing.assert_array_equal(load_report(folder, traces=False).width_ratio, loaded.width_ratio)


# ---- damaged or edited files -------------------------------------------------------------------

KW = dict(t_final=0.5, chunk_size=64, recording=sj.Recording(traces=0, worst=0))


def _truncate(path, keep=0.5):
    path.write_bytes(path.read_bytes()[: int(path.stat().st_size * keep)])


def test_load_report_names_a_damaged_edited_or_missing_file(tmp_path):
    from sandwich_jax.results import DamagedRun, load_report

    write_run(sj.run_montecarlo(sj.paper_scenario("deadzone"), 64, **KW), tmp_path)
    summary, draws = tmp_path / "summary.json", tmp_path / "draws.npz"
    original = {p: p.read_bytes() for p in (summary, draws)}
    assert load_report(tmp_path, traces=False).n == 64

    def damaged(edit, message):
        edit()
        with pytest.raises(DamagedRun, match=message) as e:
            load_report(tmp_path, traces=False)
        assert str(e.value).endswith(": run the command that wrote the folder again")
        for p, data in original.items():
            p.write_bytes(data)

    damaged(lambda: _truncate(summary), rf"^{summary} is damaged \(not valid JSON: ")
    edit_rho = lambda: summary.write_text(summary.read_text().replace('"rho": 0.15', '"rho": 0.5', 1))
    damaged(edit_rho, rf"^{summary} was edited or damaged \(its content does not match the sha256 it records\)")
    damaged(lambda: _truncate(draws), rf"^{draws} is damaged or edited \(its sha256 differs from the one summary.json records\)")
    damaged(draws.unlink, rf"^{draws} is missing")

    import json  # a run written before the sha256 were recorded: the zip's own checks still name the file

    old = {k: v for k, v in json.loads(original[summary]).items() if k not in ("sha256", "summary_sha256")}
    original[summary] = json.dumps(old).encode()
    summary.write_bytes(original[summary])
    damaged(lambda: _truncate(draws), rf"^{draws} is damaged \(BadZipFile: ")


def test_a_damaged_chunk_is_reported_and_simulated_again(tmp_path):
    sc = sj.paper_scenario("deadzone")
    full = sj.run_montecarlo(sc, 300, checkpoint_dir=tmp_path, **KW)
    chunks = sorted(tmp_path.glob("chunk_*.npz"))
    _truncate(chunks[1])
    chunks[2].write_bytes(chunks[4].read_bytes())  # a chunk of 44 draws where one of 64 belongs
    with pytest.warns(UserWarning) as seen:
        again = sj.run_montecarlo(sc, 300, checkpoint_dir=tmp_path, **KW)
    messages = [str(w.message) for w in seen]
    assert any(m.startswith(f"{chunks[1]} is damaged (BadZipFile: ") for m in messages), messages
    assert f"{chunks[2]} is damaged (ValueError: not the arrays of a chunk of 64 draws): its draws are simulated again" in messages
    assert again.timing["chunks_resumed"] == 3
    for name, arr in full.arrays().items():
        np.testing.assert_array_equal(getattr(again, name), arr, err_msg=name)
    assert sj.run_montecarlo(sc, 300, checkpoint_dir=tmp_path, **KW).timing["chunks_resumed"] == 5  # repaired


def test_merge_names_a_damaged_shard_chunk_and_rerunning_that_shard_repairs_it(tmp_path, capsys):
    import merge

    sc = sj.paper_scenario("deadzone")
    shards = [tmp_path / f"s{i}" for i in range(2)]
    for i, d in enumerate(shards):
        sj.cluster.run_shard(sc, 256, (i, 2), d / "deadzone", **KW)
    bad = shards[1] / "deadzone" / "chunk_0000000064.npz"
    _truncate(bad)
    assert merge.main(["--out", str(tmp_path / "merged"), "--no-figures", *map(str, shards)]) == 2
    err = capsys.readouterr().err
    assert (
        err
        == f"merge.py: error: {bad} is damaged (1 chunk(s) of shard 1/2): rerun that shard's command to simulate them again, then merge\n"
    )
    with pytest.warns(UserWarning, match=f"{bad} is damaged"):
        sj.cluster.run_shard(sc, 256, (1, 2), shards[1] / "deadzone", **KW)
    merged = sj.cluster.merge_shards([d / "deadzone" for d in shards])
    for name, arr in sj.run_montecarlo(sc, 256, **KW).arrays().items():
        np.testing.assert_array_equal(getattr(merged, name), arr, err_msg=name)


def test_a_damaged_finished_run_is_not_reused(tmp_path, capsys):
    args = ["--n", 64, *DEADZONE, "--no-figures", "--out", tmp_path]
    assert run_main(mc.main, *args, capsys=capsys)[0] == 0
    _truncate(tmp_path / "deadzone" / "draws.npz")
    code, _, err = run_main(mc.main, *args, capsys=capsys)
    assert code == 0 and "deadzone: compile" in err, err
    assert f"montecarlo.py: note: the run in {tmp_path / 'deadzone'} is not reused: {tmp_path / 'deadzone' / 'draws.npz'} is damaged" in err


def test_a_shard_whose_folder_is_deleted_while_it_runs_does_not_report_done(tmp_path, monkeypatch):
    import shutil

    from sandwich_jax._montecarlo import Checkpoint

    folder, real, saved = tmp_path / "deadzone", Checkpoint.save, []

    def save(self, start, result):
        if len(saved) == 2:
            shutil.rmtree(folder)  # a user removes the folder mid-run; later chunks would make it anew
        saved.append(start)
        real(self, start, result)

    monkeypatch.setattr(Checkpoint, "save", save)
    with pytest.raises(FileNotFoundError, match="2 of its 4 chunks vanished from the folder while the shard ran") as e:
        sj.cluster.run_shard(sj.paper_scenario("deadzone"), 256, (0, 1), folder, **KW)
    assert e.value.filename == str(folder / "chunk_0000000000.npz")
    assert not (folder / "shard.json").exists()  # no manifest says it is complete: merge refuses the folder


def test_finished_run_returns_a_run_only_with_its_own_provenance_and_names_a_damaged_one(tmp_path, capsys):
    import copy

    from sandwich_jax.results import DamagedRun, finished_run

    assert run_main(mc.main, "--n", 64, *DEADZONE, "--no-figures", "--out", tmp_path, capsys=capsys)[0] == 0
    folder = tmp_path / "deadzone"
    summary = json.loads((folder / "summary.json").read_text())
    recorded = summary["cli"]["provenance"]
    assert finished_run(folder, lambda: recorded) == (summary, "")
    other = copy.deepcopy(recorded)
    other["settings"]["seed"] = 7
    assert finished_run(folder, lambda: other) == (None, "other settings: seed 0 vs 7")
    assert finished_run(tmp_path / "nothing", lambda: recorded) == (None, "")
    (folder / "report.md").rename(folder / "report.old")
    assert finished_run(folder, lambda: recorded) == (None, "report.md is missing")
    (folder / "report.old").rename(folder / "report.md")
    _truncate(folder / "draws.npz")
    with pytest.raises(DamagedRun, match="draws.npz"):
        finished_run(folder, lambda: recorded)
