"""The training progress log (utils/progress) and score formatting."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from ilov3splat_ns.evaluation.metrics import format_score
from ilov3splat_ns.utils.progress import ProgressLog, format_progress, read_new_records


def test_progress_log_writes_one_line_per_logged_step(tmp_path: Path) -> None:
    path = tmp_path / "progress.jsonl"
    log = ProgressLog(path, start_step=0, end_step=600)
    # As nerfstudio's write_out_storage delivers a step's events: iteration time every step, loss at log steps.
    log.write_scalar("Train Iter (time)", 0.5, 0)
    log.write_scalar("Train Loss", 0.25, 0)
    log.write_scalar_dict("Train Loss Dict", {"rgb_loss": 0.2}, 0)
    log.write_scalar("Train Iter (time)", 0.4, 1)  # step 1 begins: step 0's line is written
    log.write_scalar("Train Loss", 0.125, 1)
    records, offset = read_new_records(path, 0)
    assert [r["step"] for r in records] == [0] and records[0]["loss"] == 0.25 and records[0]["iter_s"] == 0.5
    assert records[0]["end_step"] == 600 and records[0]["remaining_s"] == pytest.approx(599 * 0.5)
    log.flush()  # the next step's callback, or the end of training
    more, offset = read_new_records(path, offset)
    assert [(r["step"], r["loss"]) for r in more] == [(1, 0.125)] and more[0]["remaining_s"] == pytest.approx(239.2)
    assert read_new_records(path, offset) == ([], offset)
    # A resumed run appends.
    ProgressLog(path, start_step=2, end_step=4).write_scalar("Train Loss", 0.1, 2)
    assert len(path.read_text().splitlines()) == 2


def test_a_partial_line_is_read_once_complete(tmp_path: Path) -> None:
    path = tmp_path / "progress.jsonl"
    line = json.dumps({"step": 0, "end_step": 2, "loss": 1.0, "iter_s": 1.0, "elapsed_s": 1.0, "remaining_s": 1.0})
    path.write_text(line[:10])
    assert read_new_records(path, 0) == ([], 0)
    path.write_text(line + "\n")
    records, _ = read_new_records(path, 0)
    assert format_progress(records[0]) == "step 1/2  loss 1.0000  1.00 s/step  elapsed 0:01  remaining 0:01"


@pytest.mark.parametrize(
    "value, text",
    [(0.9998, "0.9998"), (0.99996, "0.99996"), (1.0, "1.000"), (0.0, "0.000"), (0.0004, "0.0004"), (0.5, "0.500")],
)
def test_scores_keep_the_digits_that_distinguish_them(value, text) -> None:
    assert format_score(value) == text
