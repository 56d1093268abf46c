"""`onepose report` prints the same table as eval.report.format_table for a written results file."""

import numpy as np
from onepose_jax.cli.main import main
from onepose_jax.eval import metrics as M
from onepose_jax.eval import report as R


def test_report_command_prints_the_table(tmp_path, capsys):
    T_gt = M.pose_matrix(np.eye(3), [0, 0, 0.5])
    T_off = M.pose_matrix(M.rotation_matrix([0, 0, 1], 4.0), [0.02, 0, 0.5])
    frames = [R.evaluate_frame("0001-a", "a-2", "0", T_gt, T_gt),
              R.evaluate_frame("0001-a", "a-2", "1", T_gt, T_off),
              R.evaluate_frame("0002-b", "b-2", "0", T_gt, None, failure="too few matches")]
    R.write_report(tmp_path, frames)
    assert main(["report", str(tmp_path / "results.json")]) == 0
    printed = capsys.readouterr().out
    assert printed.strip() == R.format_table(R.summarize(frames, M.REFERENCE_THRESHOLDS)).strip()
    # object a: frame 0 exact, frame 1 at 4 deg / 2 cm -> 1cm1deg 50 %, 5cm5deg 100 %; object b failed
    row_a = next(line for line in printed.splitlines() if line.startswith("0001-a"))
    assert "50.0%" in row_a and "100.0%" in row_a
    row_b = next(line for line in printed.splitlines() if line.startswith("0002-b"))
    assert "100.0%" not in row_b and row_b.split()[2] == "1"
