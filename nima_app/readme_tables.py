"""The README's quoted outputs, regenerated from the commands they quote.

A block of README.md such as

    <!-- generated: nima eval --seed 0 -->
    ```text
    (exactly what the command prints on stdout)
    ```
    <!-- end generated -->

holds the standard output of the ``nima`` command named in its opening marker. The commands are
deterministic (simulations with a fixed seed), so the same command prints the same text and a
block that differs is stale. The same text on the same machine, that is: numpy's BLAS picks its
kernels by processor, and a least-squares fit that differs in its last bits moves a quantity that
feeds back on itself in its fourth digit (a released handle running away for 0.5 s travels
306.6 mm with OpenBLAS's kernels for an AMD EPYC, 306.9 mm on the same processor with
``OPENBLAS_CORETYPE=Haswell``). So a block is current when its words are the same and each
number agrees with the fresh one to within one unit of its last printed digit or ``RELATIVE`` of
its value (``agrees``).

``python -m nima_app.readme_tables --write`` runs every quoted command in this process
(``nima_app.cli.main``, in a scratch folder, so that the files a command writes go nowhere) and
rewrites the blocks; ``--check`` runs them and exits 1 with a diff when a block does not agree
(``tests/test_readme_tables.py``). ``--readme PATH`` names another file.
"""

from __future__ import annotations

import argparse
import contextlib
import difflib
import io
import os
import re
import shlex
import sys
import tempfile
from pathlib import Path

README = Path(__file__).resolve().parent.parent / "README.md"
BLOCK = re.compile(r"(?P<open><!-- generated: (?P<command>[^\n]*?) -->\n)(?P<body>.*?)(?P<close><!-- end generated -->)", re.S)


NUMBER = re.compile(r"(-?\d+(?:\.\d+)?)")
RELATIVE = 0.005
"""How far a quoted number may be from the fresh one beyond its last digit (see the docstring)."""


def agrees(quoted: str, fresh: str, relative: float = RELATIVE) -> bool:
    """The same words, and each number within one unit of its last printed digit or ``relative``."""
    a, b = NUMBER.split(quoted), NUMBER.split(fresh)
    if len(a) != len(b) or a[0::2] != b[0::2]:
        return False
    for x, y in zip(a[1::2], b[1::2]):
        unit = 10.0 ** -len(x.partition(".")[2])
        if abs(float(x) - float(y)) > max(unit, relative * abs(float(x))) + 1e-12:
            return False
    return True


class ReadmeError(ValueError):
    """A marker that cannot be run: the message names the command."""


def commands(text: str) -> list[str]:
    """The commands the README's generated blocks quote, in order."""
    return [m["command"] for m in BLOCK.finditer(text)]


def run_quoted(command: str) -> str:
    """The standard output of ``command`` (``nima …``), run in this process in a scratch folder."""
    from nima_app.cli import main

    argv = shlex.split(command)
    if not argv or argv[0] != "nima":
        raise ReadmeError(f"generated block: {command!r} is not a nima command")
    out, here = io.StringIO(), os.getcwd()
    with tempfile.TemporaryDirectory(prefix="readme-tables-") as scratch:
        os.chdir(scratch)
        try:
            with contextlib.redirect_stdout(out):
                code = main(argv[1:])
        except SystemExit as exc:  # argparse
            code = exc.code
        finally:
            os.chdir(here)
    if code:
        raise ReadmeError(f"generated block: {command!r} exited with {code}")
    return out.getvalue()


def block_body(output: str) -> str:
    return f"```text\n{output.rstrip()}\n```\n"


def regenerate(text: str, run=run_quoted) -> str:
    """``text`` with every generated block holding what its command prints now."""
    return BLOCK.sub(lambda m: m["open"] + block_body(run(m["command"])) + m["close"], text)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m nima_app.readme_tables", description=__doc__.split("\n\n")[0])
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--write", action="store_true", help="rewrite the generated blocks")
    mode.add_argument("--check", action="store_true", help="exit 1, with a diff, when a block differs from its command's output")
    parser.add_argument("--readme", type=Path, default=README, help=f"the file (default {README})")
    args = parser.parse_args(argv)
    try:
        text = args.readme.read_text(encoding="utf-8")
    except OSError as exc:
        print(f"readme_tables: error: {args.readme}: cannot read: {exc.strerror or exc}", file=sys.stderr)
        return 2
    if not commands(text):
        print(f"readme_tables: error: {args.readme}: no generated blocks", file=sys.stderr)
        return 2
    try:
        fresh = regenerate(text)
    except ReadmeError as exc:
        print(f"readme_tables: error: {exc}", file=sys.stderr)
        return 2
    if args.write:
        if fresh != text:
            args.readme.write_text(fresh, encoding="utf-8")
        print(f"{args.readme}: {len(commands(text))} generated blocks {'rewritten' if fresh != text else 'already current'}")
        return 0
    if agrees(text, fresh):
        return 0
    sys.stdout.writelines(difflib.unified_diff(text.splitlines(keepends=True), fresh.splitlines(keepends=True),
                                               f"{args.readme} (as written)", f"{args.readme} (as the commands print)"))
    print(f"{args.readme}: generated blocks are stale; rewrite them with python -m nima_app.readme_tables --write",
          file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
