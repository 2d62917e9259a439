"""One-line command-line errors: ``<prog>: error: <message>`` on stderr and exit code 2, for
argparse's own refusals (an unknown flag, a value that is not a number) as for the tools' checks
of values and data.  Under ``torchrun`` every rank reaches the same verdict, so only rank 0 says
it; the other ranks exit with the same code."""

from __future__ import annotations

import argparse
import os
import sys
import time

USAGE_ERROR = 2  # argparse's exit code for a bad command line, used for bad data as well


def is_primary_process() -> bool:
    """False on the ranks other than 0 of a torchrun launch (torchrun sets RANK)."""
    return os.environ.get("RANK", "0") == "0"


# torchrun stops every worker at the first one's failure: the silent ranks give rank 0 this long
# to say what is wrong before they fail themselves (it dies unheard otherwise)
SILENT_RANK_GRACE_S = 5.0


def fail(prog: str, message: object) -> int:
    """Print ``<prog>: error: <message>`` (rank 0 only) and return the exit code for it."""
    if is_primary_process():
        print(f"{prog}: error: {message}", file=sys.stderr, flush=True)
    else:
        time.sleep(SILENT_RANK_GRACE_S)
    return USAGE_ERROR


class OneLineParser(argparse.ArgumentParser):
    """argparse that answers a bad command line with its error line only: the usage block it
    prints first runs to ~30 lines for a tool with many flags and buries the line that says what
    is wrong (``--help`` still prints it).  Subparsers are of this class too."""

    def error(self, message: str):
        self.exit(fail(self.prog, message))
