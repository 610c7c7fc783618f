"""The step probe's argument checks (the probe itself needs MJX on a GPU: not run here)."""

import pytest

from triage_worker import step_probe


@pytest.mark.parametrize("args", [["--n", "0"], ["--steps", "0"], ["--rounds", "0"]])
def test_bad_arguments_are_refused_before_anything_compiles(args, capsys):
    with pytest.raises(SystemExit) as e:
        step_probe.main(args)
    assert e.value.code == 2
    assert "must be at least 1" in capsys.readouterr().err
