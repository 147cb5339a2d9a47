"""Progress bars written to a file or a pipe do not flood it (verf.progress.progress_bar)."""

from __future__ import annotations

import io

from verf.progress import progress_bar


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_file_gets_a_few_plain_lines():
    out = io.StringIO()  # not a terminal
    bar = progress_bar(total=10_000, desc="tests", unit="test", dynamic_ncols=True, file=out)
    for _ in range(10_000):
        bar.update()
    bar.close()
    text = out.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert 1 <= len(lines) <= 3, lines  # the start and the end, not one line per update
    assert lines[-1].startswith("tests: 100%") and "10000/10000" in lines[-1]


def test_iterable_form_and_disable():
    out = io.StringIO()
    assert list(progress_bar(range(5), desc="it", file=out)) == list(range(5))
    quiet = io.StringIO()
    bar = progress_bar(total=3, disable=True, file=quiet)
    bar.update(3)
    bar.close()
    assert quiet.getvalue() == ""


def test_a_terminal_gets_the_live_bar():
    out = _Terminal()
    bar = progress_bar(total=3, desc="live", file=out, mininterval=0)
    for _ in range(3):
        bar.update()
    bar.close()
    assert "\r" in out.getvalue()
