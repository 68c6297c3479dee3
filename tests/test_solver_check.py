"""experiments.diagnostics.solver_check: the setting parser, its refusals, and a tiny run's report."""

import argparse
import json
import os
import re

import pytest

from experiments.diagnostics import solver_check


def test_parse_setting_reads_two_ints_and_refuses_the_rest():
    assert solver_check.parse_setting("4,8") == (4, 8)
    for text in ("4", "4,8,1", "a,b", ""):
        with pytest.raises(argparse.ArgumentTypeError, match="ITERATIONS,LINE_SEARCH"):
            solver_check.parse_setting(text)


@pytest.mark.parametrize("argv, message", [
    (["--envs", "0"], "--envs=0 must be >= 1"),
    (["--settings", "4,0"], r"line_search_iterations=0 \(in --reference / --settings\): allowed range \[1, 100\]"),
    (["--reference", "101,8"], r"solver_iterations=101"),
])
def test_refusals_name_the_flag_and_value(tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit):
        solver_check.main(["--out", str(tmp_path)] + argv)
    assert re.search(message, capsys.readouterr().err)


@pytest.mark.slow
def test_tiny_run_reports_every_setting_and_the_reference_against_itself(tmp_path):
    report = solver_check.main(["--out", str(tmp_path), "--tasks", "pusher", "--envs", "2", "--steps", "4",
                                "--settings", "4,8", "2,2"])
    with open(os.path.join(tmp_path, "solver_check.json")) as f:
        assert json.load(f) == json.loads(json.dumps(report))
    (task,) = report["tasks"]
    assert task["task"] == "pusher" and task["reference"] == {"solver_iterations": 4, "line_search_iterations": 8}
    same, other = task["rows"]
    assert (other["solver_iterations"], other["line_search_iterations"]) == (2, 2)
    for row in task["rows"]:
        assert len(row["one_step_error"]) == len(row["divergence"]) == task["sim_state_size"]
    assert max(same["divergence"]) == 0.0  # the same setting under the same actions: the same rollout
    assert max(same["one_step_error"]) < 1e-5
