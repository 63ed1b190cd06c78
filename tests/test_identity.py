"""What is done for speed changes no result: recording or not, every per-draw value is the same
bit for bit, and the envelope statistics from sorted draws are the same numbers (docs/performance.md)."""

import jax
import numpy as np
import pytest

import sandwich_jax as sj
from sandwich_jax import _envelope


def _bits(a):
    a = np.asarray(a)
    return a.view(np.dtype(f"u{a.dtype.itemsize}")) if a.dtype.kind == "f" else a


def _old_chunk_stats(rec, finite):
    """The statistics as computed before the sort: float64 copies reduced along the draw axis."""
    out = {"count": np.array(int(finite.sum()))}
    for name, arr in rec.items():
        vals = np.asarray(arr[finite], dtype=np.float64)
        if vals.shape[0] == 0:
            vals = np.full((1, *arr.shape[1:]), np.nan)
        for stat, value in zip(_envelope.STATS, (vals.min(0), vals.max(0), *np.quantile(vals, _envelope.QUANTILES, axis=0))):
            out[f"{name}/{stat}"] = value
    return out


@pytest.mark.parametrize("draws", [1, 2, 37, 1000])
def test_envelope_statistics_of_sorted_draws_are_the_same_numbers(draws):
    rng = np.random.default_rng(draws)
    rec = {
        "x": rng.standard_normal((draws, 9, 2)).astype(np.float32),
        "s": np.round(rng.standard_normal((draws, 9)), 1).astype(np.float32),  # ties
        "v": rng.standard_normal((draws, 9)).astype(np.float64),
    }
    rec["s"][:, 3] = np.nan  # a NaN column: the quantiles and the extremes say NaN alike
    for finite in (np.ones(draws, bool), rng.random(draws) < 0.5, np.zeros(draws, bool)):
        cut = draws // 3  # blocks of draws as the shards of a chunk come (the first may be empty)
        blocks = {name: [a[:cut], a[cut:]] for name, a in rec.items()}
        new, old = _envelope.chunk_stats(blocks, finite), _old_chunk_stats(rec, finite)
        assert new.keys() == old.keys()
        for k in old:
            assert new[k].dtype == old[k].dtype and new[k].shape == old[k].shape, k
            np.testing.assert_array_equal(new[k], old[k], err_msg=k)  # equal values (a zero's sign may differ among -0 and +0 ties)


def test_envelope_statistics_of_a_smaller_chunk_after_a_larger_are_the_same_numbers():
    """The scratch buffer a chunk's draws are sorted in is kept for the next chunk: a smaller
    chunk (fewer rows' worth of draws, some not finite) after a larger one must not read the
    larger one's draws."""
    rng = np.random.default_rng(7)
    big, small = rng.standard_normal((1000, 9)).astype(np.float32), rng.standard_normal((37, 9)).astype(np.float32)
    finite = rng.random(37) < 0.7
    _envelope.chunk_stats({"s": [big]}, np.ones(1000, bool))
    new, old = _envelope.chunk_stats({"s": [small[:20], small[20:]]}, finite), _old_chunk_stats({"s": small}, finite)
    for k in old:
        np.testing.assert_array_equal(new[k], old[k], err_msg=k)


def test_envelopes_are_the_same_on_one_device_and_on_all():
    """The recorded signals are read from each device's shard in place: the envelope of a run on
    one device and on every device (the same chunks) must be the same numbers."""
    sc = sj.paper_scenario("backlash")
    kw = dict(t_final=0.5, chunk_size=64, recording=sj.Recording(traces=0, worst=0))
    one, every = sj.run_montecarlo(sc, 100, devices=1, **kw), sj.run_montecarlo(sc, 100, **kw)
    assert one.envelope.draws == every.envelope.draws == 100
    for signal, stats in every.envelope.bands.items():
        for stat, value in stats.items():
            np.testing.assert_array_equal(one.envelope.bands[signal][stat], value, err_msg=f"{signal}/{stat}")


@pytest.mark.parametrize("dtype", ["float32", pytest.param("float64", marks=pytest.mark.slow)])
def test_recording_changes_no_per_draw_result(dtype):
    """The default recording (envelopes, traced draws) against none, in one dtype: every per-draw
    array identical, and each traced draw's values equal to its row of the run. float64 is the
    slow twin (its three programs compile in 17-29 s); float32, the main job's, is the fast one."""
    with jax.enable_x64(dtype == "float64"):
        sc = sj.paper_scenario("backlash")
        kw = dict(config=sj.SimConfig(t_final=0.5, dtype=dtype), chunk_size=64)
        recorded = sj.run_montecarlo(sc, 64, recording=sj.Recording(traces=2), **kw)
        plain = sj.run_montecarlo(sc, 64, recording=sj.Recording(0, 0, 0), **kw)
    a, b = recorded.arrays(), plain.arrays()
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(_bits(a[k]), _bits(b[k]), err_msg=k)
    tr = recorded.traces
    for j, i in enumerate(tr.indices):
        if i >= 0:  # not the nominal draw
            for k, v in tr.per_draw.items():
                np.testing.assert_array_equal(_bits(v[j]), _bits(a[k][i]), err_msg=k)
