"""Progress bars in a log file: a few whole lines per bar, not a redraw per update."""
from __future__ import annotations

import io

from imitate_data.progress import progress_bar


def test_a_bar_written_to_a_file_keeps_a_few_lines_and_its_last_state():
    log = io.StringIO()  # not a terminal, as stderr redirected to a file
    for _ in progress_bar(range(200_000), desc="record", file=log):
        pass
    lines = log.getvalue().splitlines()
    assert "\r" not in log.getvalue()
    assert 1 <= len(lines) <= 3
    assert lines[-1].startswith("record: 100%") and "200000/200000" in lines[-1]


def test_a_disabled_bar_writes_nothing():
    log = io.StringIO()
    for _ in progress_bar(range(10), file=log, disable=True):
        pass
    assert log.getvalue() == ""
