"""Progress bars that read well on a terminal and in a log file.

On a terminal a bar redraws in place. Written to a file (``imitate-data build ... 2>log``), tqdm
would append a carriage-return redraw ten times a second, thousands per stage; here each bar
writes one line per ``LOG_INTERVAL`` seconds instead, its rate and time left included, and keeps
its last line, so a log holds a few lines per stage."""
from __future__ import annotations

import sys
from typing import Any, TextIO

from tqdm import tqdm

LOG_INTERVAL = 30.0  # seconds between a bar's lines in a log file


class _Lines:
    """A stream that turns tqdm's carriage-return redraws into lines."""

    def __init__(self, stream: TextIO):
        self.stream = stream

    def write(self, text: str) -> None:
        text = text.replace("\r", "\n")
        lines = [line.rstrip() for line in text.split("\n")]
        self.stream.write("".join(f"{line}\n" for line in lines if line))

    def flush(self) -> None:
        self.stream.flush()


def progress_bar(iterable: Any = None, **kwargs: Any) -> tqdm:
    """``tqdm(iterable, **kwargs)`` on a terminal; in a file, one line per ``LOG_INTERVAL``."""
    stream = kwargs.pop("file", None) or sys.stderr
    if kwargs.get("disable") or stream.isatty():
        return tqdm(iterable, file=stream, **kwargs)
    kwargs.update(mininterval=LOG_INTERVAL, maxinterval=LOG_INTERVAL, dynamic_ncols=False, ncols=100, leave=True)
    return tqdm(iterable, file=_Lines(stream), **kwargs)
