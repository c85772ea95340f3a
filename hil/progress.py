"""Progress bars for the command line: one helper for every command.

A bar is drawn only when stderr (where it goes) is a terminal; redirected to
a file or a pipe, a tqdm bar would write hundreds of carriage-return lines,
so there it is disabled (the object still accepts every call)."""
from __future__ import annotations

import sys


def on_terminal(stream=None) -> bool:
    s = stream if stream is not None else sys.stderr
    try:
        return bool(s.isatty())
    except (AttributeError, ValueError):   # closed or replaced stream
        return False


def progress_bar(iterable=None, *, enabled: bool = True, **kwargs):
    """``tqdm(iterable, **kwargs)`` on stderr, disabled unless ``enabled`` and
    stderr is a terminal."""
    from tqdm import tqdm
    kwargs.setdefault("file", sys.stderr)
    kwargs["disable"] = not (enabled and on_terminal(kwargs["file"]))
    return tqdm(iterable, **kwargs)
