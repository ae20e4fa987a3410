"""``python -m ncic`` and the ``ncic`` console script (``pyproject.toml``): the command line of
:mod:`ncic.cli`.

Nothing is imported here at module level, on purpose: a process started by multiprocessing's
``spawn`` (the recorder's writer, ``ncic.record``) first re-imports its parent's main module —
for the console script, the script file and so this module. With ``ncic.cli`` imported here,
every recorded run's writer spent ~0.25 s of CPU importing the config schemas it never uses,
while the run waited for it to start. (``python -m ncic`` is skipped by that re-import
altogether: multiprocessing leaves a main module named ``*.__main__`` alone.)
"""

from __future__ import annotations


def main(argv: list[str] | None = None) -> int:
    from ncic.cli import main as cli_main

    return cli_main(argv)


if __name__ == "__main__":
    raise SystemExit(main())
