"""The JAX bandwidth probe: its argument checks, its byte counts, and a small run on this
machine's JAX whose results it checks itself (a probe that computed the wrong thing raises)."""

import pytest

from triage_worker import jax_bandwidth as jb


@pytest.mark.parametrize("args", [["--sizes-mib", "0"], ["--sizes-mib", "a,b"], ["--sizes-mib", ","], ["--reps", "0"]])
def test_bad_arguments_are_refused(args, capsys):
    with pytest.raises(SystemExit) as e:
        jb.main(args)
    assert e.value.code == 2
    assert "must be" in capsys.readouterr().err


def test_bytes_moved_count_reads_and_writes():
    assert jb.bytes_moved("copy", 1000) == 2000
    assert jb.bytes_moved("read", 1000) == 1000
    assert jb.bytes_moved("write", 1000) == 1000


def test_small_run_gives_every_probe_and_size(tmp_path, capsys):
    out = tmp_path / "bw.json"
    jb.main(["--sizes-mib", "1,2", "--reps", "3", "--json", str(out)])
    import json

    rows = json.loads(out.read_text())
    assert [(r["probe"], r["mib"]) for r in rows] == [(p, m) for m in (1, 2) for p in jb.PROBES]
    for r in rows:
        assert r["waited_median_ms"] > 0 and r["back_to_back_ms"] > 0
        # GB/s is the bytes moved over the time
        moved = jb.bytes_moved(r["probe"], r["mib"] << 20)
        assert r["waited_gb_s"] == pytest.approx(moved / (r["waited_median_ms"] * 1e-3) / 1e9)
    assert "| copy | 2 |" in capsys.readouterr().out


def test_a_wrong_result_is_an_error(monkeypatch):
    import jax.numpy as jnp

    real_full = jnp.full
    # a fill that writes one value too few: the probe's own check must catch it
    monkeypatch.setattr(jnp, "full", lambda shape, v, dtype: real_full(shape, v, dtype).at[0].set(0.0))
    with pytest.raises(RuntimeError, match="wrong result"):
        jb.run([1], 1, probes=("write",))
