"""The one reporter the library speaks through: results on stdout, diagnostics on stderr.

Every command's output goes through :data:`reporter` rather than scattered ``print`` calls and
``sys.stderr.write``: a command's *result* (a table, a summary, a resolved config) is
:meth:`Reporter.out`; everything about the run — progress, warnings, faults, errors — is
:meth:`Reporter.err` and its helpers, so piping a command's stdout never captures a progress
line, and a caller embedding ncic (a test, a notebook, a supervisor) can redirect or silence
the diagnostics in one place (:meth:`Reporter.redirect`).

The streams are looked up when written, not when the reporter is made, so a replaced
``sys.stdout`` / ``sys.stderr`` (pytest's capture, a daemon's log file) is honoured.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TextIO


@dataclass
class Reporter:
    """Writes a command's result to stdout and the run's diagnostics to stderr.

    ``out`` / ``err`` take ``print``'s arguments; ``warn``, ``fault`` and ``progress`` format
    the library's own kinds of diagnostic line. ``quiet`` drops diagnostics (not results, not
    faults: a fault is never silent).
    """

    stdout: TextIO | None = None
    stderr: TextIO | None = None
    quiet: bool = False

    def _out_stream(self) -> TextIO | None:
        return self.stdout if self.stdout is not None else sys.stdout

    def _err_stream(self) -> TextIO | None:
        return self.stderr if self.stderr is not None else sys.stderr

    @property
    def err_is_tty(self) -> bool:
        """Whether diagnostics go to a terminal (progress lines then overwrite themselves)."""
        s = self._err_stream()
        return s is not None and s.isatty()

    @property
    def has_err(self) -> bool:
        """False where there is no stderr at all (``pythonw``, a detached daemon)."""
        return self._err_stream() is not None

    def out(self, *parts: object, sep: str = " ", end: str = "\n") -> None:
        """A command's result, on stdout."""
        s = self._out_stream()
        if s is not None:
            s.write(sep.join(str(p) for p in parts) + end)

    def err(self, *parts: object, sep: str = " ", end: str = "\n", flush: bool = False) -> None:
        """A diagnostic (an error, a note), on stderr."""
        self._write_err(sep.join(str(p) for p in parts) + end, flush)

    def warn(self, message: str) -> None:
        """``ncic: warning: <message>`` on stderr."""
        if not self.quiet:
            self._write_err(f"ncic: warning: {message}\n", True)

    def fault(self, message: str) -> None:
        """A fault or safe stop, on its own line (after a progress line that did not end)."""
        self._write_err(f"\nncic: {message}\n", True, force=True)

    def progress(self, line: str, *, overwrite: bool) -> None:
        """A progress line; ``overwrite``: return to the line's start instead of a new line."""
        if not self.quiet:
            self._write_err(("\r" + line) if overwrite else (line + "\n"), True)

    def _write_err(self, text: str, flush: bool, force: bool = False) -> None:
        if self.quiet and not force:
            return
        s = self._err_stream()
        if s is not None:
            s.write(text)
            if flush:
                s.flush()

    @contextmanager
    def redirect(self, stdout: TextIO | None = None, stderr: TextIO | None = None,
                 quiet: bool | None = None) -> Iterator[Reporter]:
        """Temporarily send results / diagnostics elsewhere (or silence diagnostics)."""
        saved = (self.stdout, self.stderr, self.quiet)
        self.stdout = stdout if stdout is not None else self.stdout
        self.stderr = stderr if stderr is not None else self.stderr
        self.quiet = self.quiet if quiet is None else quiet
        try:
            yield self
        finally:
            self.stdout, self.stderr, self.quiet = saved


#: the process's reporter: every module of the library writes through it
reporter = Reporter()
