"""The overlap probe's argument checks (the probe itself needs MJX on a GPU: not run here)."""

import pytest

from triage_worker import overlap_probe


@pytest.mark.parametrize("args", [["--n", "3"], ["--n", "0"], ["--steps", "0"], ["--host-ms", "-1"], ["--variants", "full,sideways"], ["--variants", ","]])
def test_bad_arguments_are_refused_before_anything_compiles(args, capsys):
    with pytest.raises(SystemExit) as e:
        overlap_probe.main(args)
    assert e.value.code == 2
    assert "must be" in capsys.readouterr().err
