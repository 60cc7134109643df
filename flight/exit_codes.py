"""The exit status of every dualtrack program (docs/DESIGN.md, "Exit status"), in one place.

    0  EXIT_OK         done: the mission reached its goal, every replayed step agrees, the files are valid
    1  EXIT_FAILED     the job ran and failed: a mission that did not reach its goal, a replay that
                       diverged, a corrupted or truncated log
    2  EXIT_BAD_INPUT  bad input, nothing was started: a broken or hostile file, a bad option
  130  EXIT_INTERRUPTED  stopped by Ctrl-C (SIGINT), the shell's 128 + 2; a bench or a sweep still writes
                       what finished

`StrictParser` is argparse with its usage errors mapped to EXIT_BAD_INPUT (argparse's own is also 2, but
through sys.exit from deep inside; here it is the contract). The flight process and the command line parse
with it.
"""

from __future__ import annotations

import argparse
import sys

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2
EXIT_INTERRUPTED = 130


class StrictParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors exit with EXIT_BAD_INPUT and a one-line message."""

    def error(self, message: str):  # argparse's own usage errors are bad input too: status 2
        self.print_usage(sys.stderr)
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")
